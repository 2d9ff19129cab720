//! Chessboard camera calibration with OpenCV: `findChessboardCorners` +
//! `cornerSubPix` per view, `calibrateCamera` over the usable views, RMS reprojection
//! error. Pure: images in, intrinsics out (file handling lives in `app`).

use super::CalibError;
use nalgebra::Vector2;
use opencv::calib3d;
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector, CV_8UC1};
use opencv::imgproc;
use opencv::prelude::*;

/// Sub-pixel corner search window half-size, px: OpenCV's usual 11x11 window suits
/// squares of 20+ px in a 640x480 image.
const SUBPIX_WINDOW: i32 = 5;
/// Sub-pixel refinement stops after this many iterations...
const SUBPIX_ITERATIONS: i32 = 30;
/// ... or when a corner moves less than this, px.
const SUBPIX_EPSILON: f64 = 1e-3;

/// Fewest usable views accepted by default: 5 intrinsics + 5 distortion coefficients +
/// 6 pose parameters per view need several well-spread views to be well conditioned.
pub const DEFAULT_MIN_VIEWS: usize = 8;

/// A chessboard: inner corners per row and per column, and the square edge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Board {
    /// Inner corners along a row (the `9` of `9x6`).
    pub cols: i32,
    /// Inner corners along a column (the `6` of `9x6`).
    pub rows: i32,
    /// Square edge, m.
    pub square: f64,
}

impl Board {
    /// Parse `COLSxROWS` (e.g. `9x6`) with square edge `square` m.
    pub fn parse(spec: &str, square: f64) -> Result<Board, CalibError> {
        let bad = || {
            CalibError::Chessboard(format!(
                "board must be COLSxROWS inner corners, both >= 3, e.g. 9x6; got {spec:?}"
            ))
        };
        let (c, r) = spec.split_once(['x', 'X']).ok_or_else(bad)?;
        let cols: i32 = c.trim().parse().map_err(|_| bad())?;
        let rows: i32 = r.trim().parse().map_err(|_| bad())?;
        if cols < 3 || rows < 3 || cols > 100 || rows > 100 {
            return Err(bad());
        }
        if !(square.is_finite() && square > 0.0 && square < 1.0) {
            return Err(CalibError::Chessboard(format!(
                "square must be a size in (0, 1) m, got {square}"
            )));
        }
        Ok(Board { cols, rows, square })
    }

    /// OpenCV pattern size.
    pub fn pattern(&self) -> Size {
        Size::new(self.cols, self.rows)
    }

    /// The inner corners in the board frame (z = 0), row by row, OpenCV's order.
    pub fn object_points(&self) -> Vector<Point3f> {
        let mut v = Vector::with_capacity((self.cols * self.rows) as usize);
        for r in 0..self.rows {
            for c in 0..self.cols {
                v.push(Point3f::new(
                    (f64::from(c) * self.square) as f32,
                    (f64::from(r) * self.square) as f32,
                    0.0,
                ));
            }
        }
        v
    }
}

/// Find the board's inner corners in a gray image, refined to sub-pixel; `None` if the
/// whole board is not visible.
pub fn find_corners(gray: &Mat, board: &Board) -> Result<Option<Vector<Point2f>>, CalibError> {
    if gray.typ() != CV_8UC1 || gray.empty() {
        return Err(CalibError::Chessboard(format!(
            "calibration images must be 8-bit gray, got type {} ({}x{})",
            gray.typ(),
            gray.cols(),
            gray.rows()
        )));
    }
    let mut corners: Vector<Point2f> = Vector::new();
    let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE;
    if !calib3d::find_chessboard_corners(gray, board.pattern(), &mut corners, flags)? {
        return Ok(None);
    }
    let crit = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        SUBPIX_ITERATIONS,
        SUBPIX_EPSILON,
    )?;
    imgproc::corner_sub_pix(
        gray,
        &mut corners,
        Size::new(SUBPIX_WINDOW, SUBPIX_WINDOW),
        Size::new(-1, -1),
        crit,
    )?;
    Ok(Some(corners))
}

/// The outcome of a calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// `[k1, k2, p1, p2, k3]`.
    pub distortion: [f64; 5],
    /// RMS reprojection error over all corners, px.
    pub rms: f64,
    /// Views used.
    pub views: usize,
}

/// Calibrate from the corners found in `views` images of size `size`.
pub fn calibrate(
    views: &[Vector<Point2f>],
    board: &Board,
    size: Size,
    min_views: usize,
) -> Result<Calibration, CalibError> {
    if views.len() < min_views.max(1) {
        return Err(CalibError::Chessboard(format!(
            "only {} usable view(s) of the {}x{} board, need at least {min_views}: take more pictures with the whole board visible, at varied angles and distances",
            views.len(),
            board.cols,
            board.rows
        )));
    }
    let obj: Vector<Vector<Point3f>> = views.iter().map(|_| board.object_points()).collect();
    let img: Vector<Vector<Point2f>> = views.iter().cloned().collect();
    let mut k = Mat::default();
    let mut d = Mat::default();
    let mut rvecs: Vector<Mat> = Vector::new();
    let mut tvecs: Vector<Mat> = Vector::new();
    let rms =
        calib3d::calibrate_camera_def(&obj, &img, size, &mut k, &mut d, &mut rvecs, &mut tvecs)?;
    let at = |r: i32, c: i32| -> Result<f64, CalibError> { Ok(*k.at_2d::<f64>(r, c)?) };
    let mut dist = [0.0; 5];
    let dv = d.data_typed::<f64>()?;
    for (o, v) in dist.iter_mut().zip(dv) {
        *o = *v;
    }
    let cal = Calibration {
        fx: at(0, 0)?,
        fy: at(1, 1)?,
        cx: at(0, 2)?,
        cy: at(1, 2)?,
        distortion: dist,
        rms,
        views: views.len(),
    };
    let all = [cal.fx, cal.fy, cal.cx, cal.cy, cal.rms];
    if all
        .iter()
        .chain(cal.distortion.iter())
        .any(|v| !v.is_finite())
    {
        return Err(CalibError::Chessboard(format!(
            "diverged (non-finite result {cal:?})"
        )));
    }
    Ok(cal)
}

/// Corners as nalgebra points (for reporting and tests).
pub fn corners_vec(c: &Vector<Point2f>) -> Vec<Vector2<f64>> {
    c.iter()
        .map(|p| Vector2::new(f64::from(p.x), f64::from(p.y)))
        .collect()
}

/// Where a board view lies in the image: its corners' bounding box, as fractions of the
/// image's width and height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewFootprint {
    /// Centre, fraction of the width.
    pub cx: f64,
    /// Centre, fraction of the height.
    pub cy: f64,
    /// Width, fraction of the image width.
    pub w: f64,
    /// Height, fraction of the image height.
    pub h: f64,
}

impl ViewFootprint {
    /// The footprint of `corners` in a `width` x `height` image (`None` without corners).
    pub fn of(corners: &[Vector2<f64>], width: u32, height: u32) -> Option<ViewFootprint> {
        let (mut lo, mut hi) = (
            Vector2::repeat(f64::INFINITY),
            Vector2::repeat(f64::NEG_INFINITY),
        );
        for c in corners.iter().filter(|c| c.iter().all(|v| v.is_finite())) {
            lo = lo.inf(c);
            hi = hi.sup(c);
        }
        let (w, h) = (f64::from(width.max(1)), f64::from(height.max(1)));
        (lo.x <= hi.x && lo.y <= hi.y).then(|| ViewFootprint {
            cx: 0.5 * (lo.x + hi.x) / w,
            cy: 0.5 * (lo.y + hi.y) / h,
            w: (hi.x - lo.x) / w,
            h: (hi.y - lo.y) / h,
        })
    }

    /// Unlike `other` enough to teach a calibration something new: moved by more than
    /// `shift` (fraction of the image), or `scale` times larger or smaller, or its
    /// aspect changed by that factor (a tilt).
    pub fn differs_from(&self, other: &ViewFootprint, shift: f64, scale: f64) -> bool {
        let ratio = |a: f64, b: f64| (a.max(1e-9) / b.max(1e-9)).ln().abs();
        let area = ratio(self.w * self.h, other.w * other.h);
        let aspect = ratio(self.w / self.h.max(1e-9), other.w / other.h.max(1e-9));
        (self.cx - other.cx).abs() > shift
            || (self.cy - other.cy).abs() > shift
            || area > scale.ln()
            || aspect > scale.ln()
    }
}

/// What [`ViewSelector::offer`] made of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ViewVerdict {
    /// No whole board in the frame.
    NoBoard,
    /// The board moves: a blurred or rolling-shutter view would bias the fit.
    Moving,
    /// Still, but like a view already kept.
    Seen,
    /// Still and new: keep it.
    Keep,
}

/// Picks calibration views from a live stream: a frame is kept when the whole board is
/// seen, still (its corners moved less than `still_px` since the previous frame), and in
/// a new part of the image (unlike every view kept so far).
#[derive(Debug, Clone)]
pub struct ViewSelector {
    /// Largest corner motion between two frames that counts as still, px.
    pub still_px: f64,
    /// Least centre shift that makes a view new, fraction of the image.
    pub min_shift: f64,
    /// Least size or aspect factor that makes a view new.
    pub min_scale: f64,
    /// The previous frame's corners.
    previous: Option<Vec<Vector2<f64>>>,
    /// Footprints of the views kept.
    kept: Vec<ViewFootprint>,
}

impl ViewSelector {
    /// A selector with these thresholds.
    pub fn new(still_px: f64, min_shift: f64, min_scale: f64) -> Self {
        Self {
            still_px,
            min_shift,
            min_scale,
            previous: None,
            kept: Vec::new(),
        }
    }

    /// Judge one frame's corners (`None`: no board found) in a `width` x `height` image.
    pub fn offer(
        &mut self,
        corners: Option<&[Vector2<f64>]>,
        width: u32,
        height: u32,
    ) -> ViewVerdict {
        let Some(corners) = corners else {
            self.previous = None;
            return ViewVerdict::NoBoard;
        };
        let still = self.previous.as_ref().is_some_and(|p| {
            p.len() == corners.len()
                && p.iter()
                    .zip(corners)
                    .all(|(a, b)| (a - b).norm() <= self.still_px)
        });
        self.previous = Some(corners.to_vec());
        if !still {
            return ViewVerdict::Moving;
        }
        let Some(fp) = ViewFootprint::of(corners, width, height) else {
            return ViewVerdict::NoBoard;
        };
        if self
            .kept
            .iter()
            .all(|k| fp.differs_from(k, self.min_shift, self.min_scale))
        {
            self.kept.push(fp);
            ViewVerdict::Keep
        } else {
            ViewVerdict::Seen
        }
    }

    /// Footprints of the views kept so far.
    pub fn kept(&self) -> &[ViewFootprint] {
        &self.kept
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn board_spec_parsing() {
        let b = Board::parse("9x6", 0.025).unwrap();
        assert_eq!((b.cols, b.rows), (9, 6));
        assert_eq!(b.object_points().len(), 54);
        for bad in ["9", "9x", "x6", "2x6", "9x6x2", "axb"] {
            assert!(Board::parse(bad, 0.025).is_err(), "{bad}");
        }
        assert!(Board::parse("9x6", -1.0).is_err());
    }

    #[test]
    fn too_few_views_is_refused_with_the_count() {
        let b = Board::parse("9x6", 0.025).unwrap();
        let e = calibrate(&[], &b, Size::new(640, 480), 8)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("only 0 usable") && e.contains("at least 8"),
            "{e}"
        );
    }

    fn grid(x0: f64, y0: f64, step: f64) -> Vec<Vector2<f64>> {
        (0..6)
            .flat_map(|j| {
                (0..9).map(move |i| Vector2::new(x0 + step * i as f64, y0 + step * j as f64))
            })
            .collect()
    }

    #[test]
    fn a_view_is_kept_once_still_and_new() {
        let mut s = ViewSelector::new(1.0, 0.1, 1.3);
        let a = grid(100.0, 100.0, 20.0);
        assert_eq!(s.offer(None, 640, 480), ViewVerdict::NoBoard);
        // First sight: not yet known to be still.
        assert_eq!(s.offer(Some(&a), 640, 480), ViewVerdict::Moving);
        assert_eq!(s.offer(Some(&a), 640, 480), ViewVerdict::Keep);
        // The same place again is not new.
        assert_eq!(s.offer(Some(&a), 640, 480), ViewVerdict::Seen);
        // Moving by 5 px between frames is not still.
        let b = grid(105.0, 100.0, 20.0);
        assert_eq!(s.offer(Some(&b), 640, 480), ViewVerdict::Moving);
        // Far across the image and still: new.
        let c = grid(400.0, 250.0, 20.0);
        assert_eq!(s.offer(Some(&c), 640, 480), ViewVerdict::Moving);
        assert_eq!(s.offer(Some(&c), 640, 480), ViewVerdict::Keep);
        // Same centre as `c`, twice the size: new.
        let d = grid(320.0, 200.0, 40.0);
        let fd = ViewFootprint::of(&d, 640, 480).unwrap();
        let fc = ViewFootprint::of(&c, 640, 480).unwrap();
        assert!(fd.differs_from(&fc, 0.5, 1.3));
        assert_eq!(s.kept().len(), 2);
    }
}
