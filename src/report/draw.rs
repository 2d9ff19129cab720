//! Pictures: a world-to-pixel `Canvas` drawn with OpenCV (PNG), a small SVG writer,
//! and the plan and coverage pictures built on them.

use crate::geometry::Rect;
use crate::metrics::coverage::{CellClass, CoverageMap};
use crate::planning::{LegKind, Plan};
use crate::world::World;
use nalgebra::Vector2;
use opencv::core::{Mat, Point, Scalar, Vector, CV_8UC3};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Errors drawing or saving a picture.
#[derive(Debug, thiserror::Error)]
pub enum DrawError {
    /// OpenCV refused an operation.
    #[error("drawing failed: {0}")]
    OpenCv(#[from] opencv::Error),
    /// The file could not be written.
    #[error("{path}: cannot write picture: {reason}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// A colour, BGR.
pub type Bgr = [u8; 3];

/// Palette shared by all pictures (BGR).
pub mod colour {
    use super::Bgr;
    /// Background outside the room.
    pub const BACKGROUND: Bgr = [255, 255, 255];
    /// Free floor.
    pub const FLOOR: Bgr = [250, 250, 250];
    /// Obstacles and walls.
    pub const OBSTACLE: Bgr = [70, 70, 70];
    /// Closer than the safe distance.
    pub const UNSAFE: Bgr = [200, 200, 255];
    /// The planned path.
    pub const PATH: Bgr = [200, 90, 20];
    /// The perimeter pass.
    pub const PERIMETER: Bgr = [40, 150, 40];
    /// Transfers between legs.
    pub const LINK: Bgr = [160, 160, 160];
    /// Start marker.
    pub const START: Bgr = [0, 170, 0];
    /// End marker.
    pub const END: Bgr = [0, 0, 220];
    /// Covered floor.
    pub const COVERED: Bgr = [90, 200, 90];
    /// Covered more than once.
    pub const OVERLAP: Bgr = [40, 140, 40];
    /// Covered by the touch-up after the plan (and not before).
    pub const TOUCH_UP: Bgr = [230, 160, 40];
    /// Reachable but missed.
    pub const MISSED: Bgr = [60, 60, 230];
    /// Free but unreachable.
    pub const UNREACHABLE: Bgr = [190, 190, 190];
    /// Text.
    pub const TEXT: Bgr = [20, 20, 20];
    /// Tags.
    pub const TAG: Bgr = [160, 40, 160];
}

fn scalar(c: Bgr) -> Scalar {
    Scalar::new(c[0] as f64, c[1] as f64, c[2] as f64, 0.0)
}

/// Pixels of margin around the room, room for the caption.
const MARGIN: i32 = 30;

/// A picture of the room with world coordinates (m, y up) mapped to pixels.
pub struct Canvas {
    img: Mat,
    /// Pixels per metre.
    scale: f64,
    /// Room height, m (to flip y).
    height_m: f64,
}

impl Canvas {
    /// A canvas for a `width_m` x `height_m` room at `scale` pixels per metre.
    pub fn new(width_m: f64, height_m: f64, scale: f64) -> Result<Canvas, DrawError> {
        let w = (width_m * scale).ceil() as i32 + 2 * MARGIN;
        let h = (height_m * scale).ceil() as i32 + 2 * MARGIN + 20;
        let img = Mat::new_rows_cols_with_default(h, w, CV_8UC3, scalar(colour::BACKGROUND))?;
        Ok(Canvas {
            img,
            scale,
            height_m,
        })
    }

    /// The pixel of a world point.
    pub fn px(&self, p: Vector2<f64>) -> Point {
        Point::new(
            MARGIN + (p.x * self.scale).round() as i32,
            MARGIN + ((self.height_m - p.y) * self.scale).round() as i32,
        )
    }

    /// Fill a polygon given in world coordinates.
    pub fn fill_polygon(&mut self, pts: &[Vector2<f64>], c: Bgr) -> Result<(), DrawError> {
        let poly: Vector<Point> = pts.iter().map(|&p| self.px(p)).collect();
        let polys: Vector<Vector<Point>> = std::iter::once(poly).collect();
        imgproc::fill_poly(
            &mut self.img,
            &polys,
            scalar(c),
            imgproc::LINE_AA,
            0,
            Point::new(0, 0),
        )?;
        Ok(())
    }

    /// A polyline in world coordinates.
    pub fn polyline(
        &mut self,
        pts: &[Vector2<f64>],
        c: Bgr,
        thickness: i32,
    ) -> Result<(), DrawError> {
        for w in pts.windows(2) {
            let (a, b) = (self.px(w[0]), self.px(w[1]));
            imgproc::line(
                &mut self.img,
                a,
                b,
                scalar(c),
                thickness,
                imgproc::LINE_AA,
                0,
            )?;
        }
        Ok(())
    }

    /// An arrow head at the middle of segment a-b, showing the direction of travel.
    pub fn arrow_mid(&mut self, a: Vector2<f64>, b: Vector2<f64>, c: Bgr) -> Result<(), DrawError> {
        let d = b - a;
        let len = d.norm();
        if len * self.scale < 12.0 {
            return Ok(());
        }
        let m = (a + b) * 0.5;
        let back = m - d / len * (6.0 / self.scale);
        let (p0, p1) = (self.px(back), self.px(m));
        imgproc::arrowed_line(
            &mut self.img,
            p0,
            p1,
            scalar(c),
            1,
            imgproc::LINE_AA,
            0,
            1.0,
        )?;
        Ok(())
    }

    /// A circle of `r_px` pixels at a world point.
    pub fn circle(
        &mut self,
        p: Vector2<f64>,
        r_px: i32,
        c: Bgr,
        filled: bool,
    ) -> Result<(), DrawError> {
        let t = if filled { imgproc::FILLED } else { 1 };
        let center = self.px(p);
        imgproc::circle(
            &mut self.img,
            center,
            r_px,
            scalar(c),
            t,
            imgproc::LINE_AA,
            0,
        )?;
        Ok(())
    }

    /// A line of text with its top-left corner at pixel (x, y).
    pub fn text(&mut self, x: i32, y: i32, s: &str, c: Bgr) -> Result<(), DrawError> {
        imgproc::put_text(
            &mut self.img,
            s,
            Point::new(x, y + 12),
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.42,
            scalar(c),
            1,
            imgproc::LINE_AA,
            false,
        )?;
        Ok(())
    }

    /// A caption under the room.
    pub fn caption(&mut self, s: &str) -> Result<(), DrawError> {
        let y = MARGIN + (self.height_m * self.scale).ceil() as i32 + 6;
        self.text(MARGIN, y, s, colour::TEXT)
    }

    /// Paint grid cells (`nx` x `ny`, edge `cell` m) with `f(k)`'s colour.
    pub fn cells(
        &mut self,
        nx: usize,
        ny: usize,
        cell: f64,
        f: impl Fn(usize) -> Option<Bgr>,
    ) -> Result<(), DrawError> {
        let px = cell * self.scale;
        for j in 0..ny {
            for i in 0..nx {
                let Some(c) = f(j * nx + i) else { continue };
                let x0 = MARGIN + (i as f64 * px).round() as i32;
                let x1 = MARGIN + ((i + 1) as f64 * px).round() as i32;
                let y1 = MARGIN + ((self.height_m - j as f64 * cell) * self.scale).round() as i32;
                let y0 =
                    MARGIN + ((self.height_m - (j + 1) as f64 * cell) * self.scale).round() as i32;
                for y in y0.max(0)..y1.min(self.img.rows()) {
                    for x in x0.max(0)..x1.min(self.img.cols()) {
                        let p = self.img.at_2d_mut::<opencv::core::Vec3b>(y, x)?;
                        *p = opencv::core::Vec3b::from(c);
                    }
                }
            }
        }
        Ok(())
    }

    /// A closed outline through world points.
    pub fn outline(
        &mut self,
        pts: &[Vector2<f64>],
        c: Bgr,
        thickness: i32,
    ) -> Result<(), DrawError> {
        let mut closed = pts.to_vec();
        if let Some(&first) = pts.first() {
            closed.push(first);
        }
        self.polyline(&closed, c, thickness)
    }

    /// An ellipse with semi-axes `(a, b)` m, the `a` axis at `angle` rad (CCW in the
    /// world) around a world point.
    pub fn ellipse(
        &mut self,
        center: Vector2<f64>,
        (a, b): (f64, f64),
        angle: f64,
        c: Bgr,
        thickness: i32,
    ) -> Result<(), DrawError> {
        let ax = |m: f64| ((m * self.scale).round() as i32).clamp(1, 20_000);
        let p = self.px(center);
        imgproc::ellipse(
            &mut self.img,
            p,
            opencv::core::Size::new(ax(a), ax(b)),
            // Pixel y points down: a CCW world angle is CW on screen.
            -angle.to_degrees(),
            0.0,
            360.0,
            scalar(c),
            thickness,
            imgproc::LINE_AA,
            0,
        )?;
        Ok(())
    }

    /// The picture's size and its pixels, BGR, row by row.
    pub fn bgr(&self) -> Result<(u16, u16, Vec<u8>), DrawError> {
        let (w, h) = (self.img.cols(), self.img.rows());
        let dim = |v: i32| u16::try_from(v).unwrap_or(u16::MAX);
        let bytes = if self.img.is_continuous() {
            self.img.data_bytes()?.to_vec()
        } else {
            self.img.try_clone()?.data_bytes()?.to_vec()
        };
        Ok((dim(w), dim(h), bytes))
    }

    /// Write the picture as PNG.
    pub fn save(&self, path: &Path) -> Result<(), DrawError> {
        write_png(&self.img, path)
    }
}

/// Encode `img` as PNG at `path`.
fn write_png(img: &Mat, path: &Path) -> Result<(), DrawError> {
    let ok = imgcodecs::imwrite(path, img, &Vector::new()).map_err(|e| DrawError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    if ok {
        Ok(())
    } else {
        Err(DrawError::Write {
            path: path.to_path_buf(),
            reason: "OpenCV could not encode or write the file".into(),
        })
    }
}

/// The outline of `rect` grown by `d` (a rounded rectangle), counter-clockwise.
pub fn offset_outline(rect: &Rect, d: f64, arc_steps: usize) -> Vec<Vector2<f64>> {
    let h = rect.half();
    let pose = rect.pose();
    let corners = [
        (h.x, h.y, 0.0),
        (-h.x, h.y, 0.5 * PI),
        (-h.x, -h.y, PI),
        (h.x, -h.y, 1.5 * PI),
    ];
    let mut out = Vec::new();
    for (cx, cy, a0) in corners {
        for s in 0..=arc_steps {
            let a = a0 + 0.5 * PI * s as f64 / arc_steps as f64;
            out.push(pose.transform_point(Vector2::new(cx + d * a.cos(), cy + d * a.sin())));
        }
    }
    out
}

/// Draw the room: floor, the unsafe band of width `safe_dist`, obstacles, tags.
pub fn draw_room(cv: &mut Canvas, world: &World, safe_dist: Option<f64>) -> Result<(), DrawError> {
    let room = world.room().corners();
    cv.fill_polygon(&room, colour::OBSTACLE)?;
    let inner = Rect::new(
        world.room().center,
        world.room().size - Vector2::new(0.004, 0.004),
        0.0,
    );
    if let Some(d) = safe_dist {
        cv.fill_polygon(&inner.corners(), colour::UNSAFE)?;
        let w = (world.width - 2.0 * d).max(0.0);
        let h = (world.height - 2.0 * d).max(0.0);
        let safe = Rect::new(world.room().center, Vector2::new(w, h), 0.0);
        cv.fill_polygon(&safe.corners(), colour::FLOOR)?;
        for o in &world.obstacles {
            cv.fill_polygon(&offset_outline(o, d, 8), colour::UNSAFE)?;
        }
    } else {
        cv.fill_polygon(&inner.corners(), colour::FLOOR)?;
    }
    for o in &world.obstacles {
        cv.fill_polygon(&o.corners(), colour::OBSTACLE)?;
    }
    draw_tags(cv, world)
}

/// Tags as short bars on their walls with their ids.
pub fn draw_tags(cv: &mut Canvas, world: &World) -> Result<(), DrawError> {
    for t in &world.tags {
        let along = Vector2::new(-t.pose.yaw.sin(), t.pose.yaw.cos()) * (t.size * 0.5);
        let c = t.pose.translation();
        cv.polyline(&[c - along, c + along], colour::TAG, 3)?;
        let n = Vector2::new(t.pose.yaw.cos(), t.pose.yaw.sin());
        let p = cv.px(c + n * 0.06);
        cv.text(p.x - 6, p.y - 8, &t.id.to_string(), colour::TAG)?;
    }
    Ok(())
}

/// Pixels per metre so the longer side of the room is about 800 px.
pub fn default_scale(world: &World) -> f64 {
    800.0 / world.width.max(world.height)
}

/// The plan picture: room, unsafe band, path with direction, start and end.
pub fn plan_png(world: &World, plan: &Plan, caption: &str, path: &Path) -> Result<(), DrawError> {
    let mut cv = Canvas::new(world.width, world.height, default_scale(world))?;
    draw_room(&mut cv, world, Some(plan.safe_dist))?;
    for leg in &plan.legs {
        let c = match leg.kind {
            LegKind::Row => colour::PATH,
            LegKind::Perimeter => colour::PERIMETER,
            LegKind::Link | LegKind::Spin => colour::LINK,
        };
        cv.polyline(&leg.points, c, 2)?;
        for w in leg.points.windows(2) {
            cv.arrow_mid(w[0], w[1], c)?;
        }
    }
    if let (Some(a), Some(b)) = (plan.waypoints.first(), plan.waypoints.last()) {
        cv.circle(a.pos(), 7, colour::START, true)?;
        cv.circle(b.pos(), 7, colour::END, true)?;
    }
    cv.caption(caption)?;
    cv.save(path)
}

/// The coverage picture: covered, covered twice, missed-but-reachable, unreachable,
/// obstacle, each in its colour.
pub fn coverage_png(
    world: &World,
    map: &CoverageMap,
    before_touch_up: Option<&CoverageMap>,
    caption: &str,
    path: &Path,
) -> Result<(), DrawError> {
    let mut cv = Canvas::new(world.width, world.height, default_scale(world))?;
    cv.cells(map.nx, map.ny, map.cell, |k| {
        let touched = before_touch_up.is_some_and(|b| b.visits.get(k) == Some(&0));
        Some(match (map.class[k], map.visits[k]) {
            (CellClass::Obstacle, _) => colour::OBSTACLE,
            (_, v) if v > 0 && touched => colour::TOUCH_UP,
            (_, v) if v > 1 => colour::OVERLAP,
            (_, 1) => colour::COVERED,
            (CellClass::Reachable, _) => colour::MISSED,
            (CellClass::Unreachable, _) => colour::UNREACHABLE,
        })
    })?;
    draw_tags(&mut cv, world)?;
    cv.caption(caption)?;
    cv.save(path)
}

/// The plan picture as SVG text (same content as the PNG, in metres, y up).
pub fn plan_svg(world: &World, plan: &Plan) -> String {
    let s = 400.0 / world.width.max(world.height);
    let (w, h) = (world.width * s, world.height * s);
    let m = 10.0;
    let mut out = String::new();
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{:.0}" height="{:.0}" viewBox="{} {} {} {}">"#,
        w + 2.0 * m,
        h + 2.0 * m,
        -m,
        -m,
        w + 2.0 * m,
        h + 2.0 * m
    );
    let pt = |p: Vector2<f64>| format!("{:.2},{:.2}", p.x * s, (world.height - p.y) * s);
    let poly = |pts: &[Vector2<f64>], fill: &str| -> String {
        let p: Vec<String> = pts.iter().map(|&q| pt(q)).collect();
        format!(r#"<polygon points="{}" fill="{fill}"/>"#, p.join(" "))
    };
    let d = plan.safe_dist;
    let _ = writeln!(
        out,
        r##"<rect x="0" y="0" width="{w:.2}" height="{h:.2}" fill="#ffc8c8" stroke="#464646" stroke-width="2"/>"##
    );
    let safe = Rect::new(
        world.room().center,
        Vector2::new(
            (world.width - 2.0 * d).max(0.0),
            (world.height - 2.0 * d).max(0.0),
        ),
        0.0,
    );
    let _ = writeln!(out, "{}", poly(&safe.corners(), "#fafafa"));
    for o in &world.obstacles {
        let _ = writeln!(out, "{}", poly(&offset_outline(o, d, 8), "#ffc8c8"));
        let _ = writeln!(out, "{}", poly(&o.corners(), "#464646"));
    }
    for leg in &plan.legs {
        let colour = match leg.kind {
            LegKind::Row => "#145ac8",
            LegKind::Perimeter => "#289628",
            LegKind::Link | LegKind::Spin => "#a0a0a0",
        };
        let p: Vec<String> = leg.points.iter().map(|&q| pt(q)).collect();
        let _ = writeln!(
            out,
            r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="1.5"/>"#,
            p.join(" ")
        );
    }
    if let (Some(a), Some(b)) = (plan.waypoints.first(), plan.waypoints.last()) {
        let (pa, pb) = (pt(a.pos()), pt(b.pos()));
        let (ax, ay) = pa.split_once(',').unwrap_or(("0", "0"));
        let (bx, by) = pb.split_once(',').unwrap_or(("0", "0"));
        let _ = writeln!(
            out,
            r##"<circle cx="{ax}" cy="{ay}" r="5" fill="#00aa00"/>"##
        );
        let _ = writeln!(
            out,
            r##"<circle cx="{bx}" cy="{by}" r="5" fill="#dc0000"/>"##
        );
    }
    out.push_str("</svg>\n");
    out
}

/// One curve of a chart panel.
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    /// x values.
    pub xs: Vec<f64>,
    /// y values (same length).
    pub ys: Vec<f64>,
    /// Colour.
    pub colour: Bgr,
    /// Thickness, px.
    pub thickness: i32,
}

/// A filled band between two curves of a chart panel (e.g. +-3 sigma).
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    /// x values.
    pub xs: Vec<f64>,
    /// Lower edge.
    pub lo: Vec<f64>,
    /// Upper edge.
    pub hi: Vec<f64>,
    /// Fill colour.
    pub colour: Bgr,
}

/// One panel of a chart: bands drawn first, then lines.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Title (top left), with the unit.
    pub title: String,
    /// Filled bands, back to front.
    pub bands: Vec<Band>,
    /// Curves, back to front.
    pub lines: Vec<Line>,
}

/// Chart geometry, px.
const CHART_W: i32 = 900;
const PANEL_H: i32 = 230;
const CHART_LEFT: i32 = 80;
const CHART_RIGHT: i32 = 20;
const PANEL_TOP: i32 = 24;
const PANEL_BOTTOM: i32 = 22;

/// Panels stacked vertically over a shared x axis, saved as PNG.
pub fn panels_png(
    panels: &[Panel],
    x_label: &str,
    caption: &str,
    path: &Path,
) -> Result<(), DrawError> {
    let n = panels.len().max(1) as i32;
    let h = n * PANEL_H + 40;
    let mut img = Mat::new_rows_cols_with_default(h, CHART_W, CV_8UC3, scalar(colour::BACKGROUND))?;
    let finite = |v: &f64| v.is_finite();
    let all_x = panels.iter().flat_map(|p| {
        p.lines
            .iter()
            .flat_map(|l| l.xs.iter())
            .chain(p.bands.iter().flat_map(|b| b.xs.iter()))
    });
    let (x0, x1) = range(all_x.copied().filter(finite), 0.0);
    let text = |img: &mut Mat, x: i32, y: i32, s: &str| -> Result<(), DrawError> {
        imgproc::put_text(
            img,
            s,
            Point::new(x, y),
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.4,
            scalar(colour::TEXT),
            1,
            imgproc::LINE_AA,
            false,
        )?;
        Ok(())
    };
    for (k, p) in panels.iter().enumerate() {
        let top = k as i32 * PANEL_H + PANEL_TOP;
        let bottom = (k as i32 + 1) * PANEL_H - PANEL_BOTTOM;
        let (left, right) = (CHART_LEFT, CHART_W - CHART_RIGHT);
        let ys = p
            .lines
            .iter()
            .flat_map(|l| l.ys.iter())
            .chain(p.bands.iter().flat_map(|b| b.lo.iter().chain(b.hi.iter())));
        let (y0, y1) = range(ys.copied().filter(finite), 0.05);
        let px = |x: f64, y: f64| {
            let fx = (x - x0) / (x1 - x0);
            let fy = (y - y0) / (y1 - y0);
            Point::new(
                left + (fx * (right - left) as f64).round() as i32,
                bottom - (fy * (bottom - top) as f64).round() as i32,
            )
        };
        for b in &p.bands {
            let mut poly: Vector<Point> = Vector::new();
            for (x, y) in b.xs.iter().zip(&b.hi) {
                if x.is_finite() && y.is_finite() {
                    poly.push(px(*x, *y));
                }
            }
            for (x, y) in b.xs.iter().zip(&b.lo).rev() {
                if x.is_finite() && y.is_finite() {
                    poly.push(px(*x, *y));
                }
            }
            if poly.len() >= 3 {
                let polys: Vector<Vector<Point>> = std::iter::once(poly).collect();
                imgproc::fill_poly(
                    &mut img,
                    &polys,
                    scalar(b.colour),
                    imgproc::LINE_8,
                    0,
                    Point::new(0, 0),
                )?;
            }
        }
        if y0 < 0.0 && y1 > 0.0 {
            imgproc::line(
                &mut img,
                px(x0, 0.0),
                px(x1, 0.0),
                scalar(colour::LINK),
                1,
                imgproc::LINE_8,
                0,
            )?;
        }
        for l in &p.lines {
            let pts: Vector<Point> =
                l.xs.iter()
                    .zip(&l.ys)
                    .filter(|(x, y)| x.is_finite() && y.is_finite())
                    .map(|(x, y)| px(*x, *y))
                    .collect();
            let polys: Vector<Vector<Point>> = std::iter::once(pts).collect();
            imgproc::polylines(
                &mut img,
                &polys,
                false,
                scalar(l.colour),
                l.thickness,
                imgproc::LINE_AA,
                0,
            )?;
        }
        imgproc::rectangle(
            &mut img,
            opencv::core::Rect::new(left, top, right - left, bottom - top),
            scalar(colour::TEXT),
            1,
            imgproc::LINE_8,
            0,
        )?;
        for i in 0..=4 {
            let y = y0 + (y1 - y0) * i as f64 / 4.0;
            let q = px(x0, y);
            imgproc::line(
                &mut img,
                Point::new(left - 4, q.y),
                Point::new(left, q.y),
                scalar(colour::TEXT),
                1,
                imgproc::LINE_8,
                0,
            )?;
            text(&mut img, 4, q.y + 4, &format!("{y:.3}"))?;
        }
        for i in 0..=6 {
            let x = x0 + (x1 - x0) * i as f64 / 6.0;
            let q = px(x, y0);
            imgproc::line(
                &mut img,
                Point::new(q.x, bottom),
                Point::new(q.x, bottom + 4),
                scalar(colour::TEXT),
                1,
                imgproc::LINE_8,
                0,
            )?;
            text(&mut img, q.x - 10, bottom + 16, &format!("{x:.0}"))?;
        }
        text(&mut img, left + 6, top - 6, &p.title)?;
    }
    text(&mut img, CHART_W / 2 - 20, h - 22, x_label)?;
    text(&mut img, CHART_LEFT, h - 6, caption)?;
    write_png(&img, path)
}

/// The range of finite values, padded by `pad` of its width; [-1, 1] when empty, +-1
/// around a single value.
fn range(v: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    if !lo.is_finite() || !hi.is_finite() {
        return (-1.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 1.0, hi + 1.0);
    }
    let pad = pad * (hi - lo);
    (lo - pad, hi + pad)
}
