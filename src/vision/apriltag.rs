//! The only `unsafe` in the crate: a safe wrapper over apriltag-sys (the AprilRobotics C
//! detector, linked from Debian's libapriltag 3.x). It owns the C detector and family,
//! detects on a borrowed 8-bit gray image, copies the results into plain Rust values and
//! frees every C object it receives.
//!
//! # Layout and symbols
//! apriltag-sys 0.4 ships bindings pre-generated from apriltag 3.4.5. Their
//! `apriltag_detector`, `apriltag_detection`, `apriltag_family`, `image_u8` and `zarray`
//! layouts were checked field by field against Debian's `/usr/include/apriltag` 3.3
//! (identical; the layout test below pins the sizes). Two things differ, and this file
//! works around both:
//! * `matd_t`: 3.3 stores the matrix inline (`double data[]`), 3.4.5 through a pointer.
//!   The bindings' `matd_t` is therefore never dereferenced: the detection's homography
//!   is recomputed from its four corners (the C library derives the corners from the
//!   homography, so the two are the same map), and the one call that exchanges matrices
//!   (`estimate_tag_pose`, for the benchmark) uses [`Matd3`], the 3.3 layout.
//! * Debian's library exports only the `apriltag_*`/`tag*`/`estimate_tag_pose` symbols,
//!   not `image_u8_destroy` or `matd_destroy`. In 3.x those are `free(buf); free(im)`
//!   and `free(m)` (single allocation), so the C objects are released with libc `free`
//!   (the allocator the library itself uses).
//!
//! # Thread safety
//! The C detector keeps mutable per-call state inside `apriltag_detector_t` (its
//! time profile, quad/edge counters, the worker pool it lazily recreates) and the family
//! holds its quick-decode table in `impl`. Nothing in either is tied to the thread that
//! created it (no thread-locals; the worker threads are joined by
//! `apriltag_detector_destroy`), so a [`Detector`] may move to another thread (`Send`).
//! Two threads must never call `apriltag_detector_detect` on the same detector at once,
//! which `detect(&mut self)` enforces; the type is therefore not `Sync`. Each detector
//! owns its own family object: two detectors never share a quick-decode table.

use super::error::VisionError;
use apriltag_sys as sys;
use nalgebra::{Matrix3, Rotation3, Vector2, Vector3};
use serde::Deserialize;
use std::ptr::NonNull;

/// The tag families this product supports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum TagFamily {
    /// 36-bit code, Hamming distance 11 (587 codes): the default, most robust.
    #[serde(rename = "tag36h11")]
    Tag36h11,
    /// 25-bit code, Hamming distance 9 (35 codes): smaller cells, detected farther away.
    #[serde(rename = "tag25h9")]
    Tag25h9,
    /// The AprilTag 3 recommended family (2115 codes); its detection square lies inside
    /// a white-bordered data ring.
    #[serde(rename = "tagStandard41h12")]
    TagStandard41h12,
}

impl TagFamily {
    /// The family's name as the C library and config spell it.
    pub fn name(self) -> &'static str {
        match self {
            TagFamily::Tag36h11 => "tag36h11",
            TagFamily::Tag25h9 => "tag25h9",
            TagFamily::TagStandard41h12 => "tagStandard41h12",
        }
    }

    /// Parse a family name.
    pub fn parse(s: &str) -> Result<TagFamily, VisionError> {
        match s {
            "tag36h11" => Ok(TagFamily::Tag36h11),
            "tag25h9" => Ok(TagFamily::Tag25h9),
            "tagStandard41h12" => Ok(TagFamily::TagStandard41h12),
            other => Err(VisionError::UnknownFamily(other.to_string())),
        }
    }
}

impl std::fmt::Display for TagFamily {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An owned C tag family (`apriltag_family_t`), destroyed with its family's destructor.
struct Family {
    /// Non-null pointer returned by `<family>_create`, owned exclusively.
    ptr: NonNull<sys::apriltag_family_t>,
    /// Which destructor to call.
    kind: TagFamily,
}

impl Family {
    fn new(kind: TagFamily) -> Result<Family, VisionError> {
        // SAFETY: the create functions take no arguments and return a freshly allocated
        // family (or null on allocation failure, checked below). We own it until Drop.
        let raw = unsafe {
            match kind {
                TagFamily::Tag36h11 => sys::tag36h11_create(),
                TagFamily::Tag25h9 => sys::tag25h9_create(),
                TagFamily::TagStandard41h12 => sys::tagStandard41h12_create(),
            }
        };
        let ptr = NonNull::new(raw).ok_or(VisionError::NullFromC("tag family create"))?;
        Ok(Family { ptr, kind })
    }

    /// Facts about the family's layout, read once.
    fn info(&self) -> FamilyInfo {
        // SAFETY: `ptr` is a valid family for our lifetime; we only read plain fields.
        let f = unsafe { self.ptr.as_ref() };
        FamilyInfo {
            ncodes: f.ncodes,
            total_width: f.total_width,
            width_at_border: f.width_at_border,
        }
    }
}

impl Drop for Family {
    fn drop(&mut self) {
        let p = self.ptr.as_ptr();
        // SAFETY: `p` came from the matching `_create` and is destroyed exactly once,
        // here. A detector that referenced it has been destroyed before (Detector's Drop
        // runs before its fields are dropped).
        unsafe {
            match self.kind {
                TagFamily::Tag36h11 => sys::tag36h11_destroy(p),
                TagFamily::Tag25h9 => sys::tag25h9_destroy(p),
                TagFamily::TagStandard41h12 => sys::tagStandard41h12_destroy(p),
            }
        }
    }
}

/// Layout facts of a family, needed to render and to measure its tags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FamilyInfo {
    /// Number of codes (valid ids are `0..ncodes`).
    pub ncodes: u32,
    /// Cells across the whole bitmap, white border included (10 for tag36h11).
    pub total_width: i32,
    /// Cells across the square whose corners the detector reports (8 for tag36h11: the
    /// black square). The configured tag size is this square's edge.
    pub width_at_border: i32,
}

/// Layout facts of `family`.
pub fn family_info(family: TagFamily) -> Result<FamilyInfo, VisionError> {
    Ok(Family::new(family)?.info())
}

/// The tag bitmap as the C library draws it (`apriltag_to_image`): `total_width` x
/// `total_width` gray pixels, one per cell, row-major, white border included, upright
/// (the orientation in which the detector reports corners in the order of
/// [`super::tag::tag_corners`]).
pub fn tag_bitmap(family: TagFamily, id: u32) -> Result<(FamilyInfo, Vec<u8>), VisionError> {
    let fam = Family::new(family)?;
    let info = fam.info();
    if id >= info.ncodes {
        return Err(VisionError::TagIdOutOfRange {
            family: family.name(),
            id,
            codes: info.ncodes,
        });
    }
    // SAFETY: `fam` is valid and `id < ncodes` (the C function asserts that and would
    // abort otherwise). The returned image is freshly allocated and owned by us.
    let img = unsafe { sys::apriltag_to_image(fam.ptr.as_ptr(), id) };
    let img = NonNull::new(img).ok_or(VisionError::NullFromC("apriltag_to_image"))?;
    let guard = ImageGuard(img);
    // SAFETY: `img` is a valid image_u8 until `guard` drops; its buffer holds `height`
    // rows of `stride` bytes with `width <= stride`.
    let (w, h, stride, buf) = unsafe {
        let im = guard.0.as_ref();
        (im.width, im.height, im.stride, im.buf)
    };
    if w != info.total_width || h != info.total_width || stride < w || buf.is_null() {
        return Err(VisionError::BadImage(format!(
            "apriltag_to_image gave {w}x{h} (stride {stride}), expected {0}x{0}",
            info.total_width
        )));
    }
    let (wu, hu, su) = (w as usize, h as usize, stride as usize);
    // SAFETY: checked above: non-null buffer of at least `h * stride` bytes, valid while
    // `guard` lives (until the end of this function); we copy it out.
    let all = unsafe { std::slice::from_raw_parts(buf, su * hu) };
    let mut out = Vec::with_capacity(wu * hu);
    for row in all.chunks_exact(su) {
        out.extend_from_slice(&row[..wu]);
    }
    Ok((info, out))
}

extern "C" {
    /// libc's `free`, the allocator libapriltag uses (see "Layout and symbols").
    fn free(ptr: *mut std::ffi::c_void);
}

/// Frees an `image_u8_t` from the C library.
struct ImageGuard(NonNull<sys::image_u8_t>);

impl Drop for ImageGuard {
    fn drop(&mut self) {
        // SAFETY: the image and its buffer were allocated by the C library with calloc;
        // this is `image_u8_destroy` (not exported by Debian's build), run once.
        unsafe {
            free(self.0.as_ref().buf.cast());
            free(self.0.as_ptr().cast());
        }
    }
}

/// Detector settings (the `[vision]` keys that go into the C detector).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectorParams {
    /// Tag family.
    pub family: TagFamily,
    /// Quad detection on an image decimated by this factor (1 = full resolution).
    pub quad_decimate: f32,
    /// Gaussian blur sigma before quad detection (negative sharpens; 0 = off).
    pub quad_sigma: f32,
    /// Worker threads inside the C detector.
    pub nthreads: u32,
    /// Snap quad edges to strong gradients of the full-resolution image.
    pub refine_edges: bool,
    /// Sharpening of the decoded bit samples.
    pub decode_sharpening: f64,
    /// Largest number of corrected bit errors (also sizes the quick-decode table).
    pub max_hamming: u32,
    /// Detections with a smaller decision margin are dropped.
    pub min_decision_margin: f32,
}

impl Default for DetectorParams {
    fn default() -> Self {
        Self {
            family: TagFamily::Tag36h11,
            quad_decimate: 2.0,
            quad_sigma: 0.0,
            nthreads: 1,
            refine_edges: true,
            decode_sharpening: 0.25,
            max_hamming: 1,
            min_decision_margin: 30.0,
        }
    }
}

/// Largest `max_hamming` accepted: the quick-decode table for 3 corrected bits of
/// tag36h11 takes hundreds of MB (the C library's own default is 2).
pub const MAX_HAMMING_LIMIT: u32 = 2;

/// Smallest image side the detector accepts, px: below this no tag can be decoded and
/// the C library's tiling (4 px tiles after decimation) degenerates.
pub const MIN_IMAGE_SIDE: u32 = 32;

/// What the C library's pixel coordinates exceed OpenCV's, px: it puts the image's
/// top-left corner at (0, 0), so pixel centres sit at half-integers, while OpenCV (and
/// [`super::camera::CameraModel`]) put the first pixel's centre at (0, 0). Rendered
/// frames at every decimation show that offset in x and y.
pub const APRILTAG_PIXEL_OFFSET: f64 = 0.5;

/// A borrowed 8-bit gray image: `height` rows of `stride` bytes, the first `width` of
/// each row being pixels.
#[derive(Debug, Clone, Copy)]
pub struct GrayImage<'a> {
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bytes from one row to the next (>= width).
    pub stride: usize,
    /// The pixels; at least `(height - 1) * stride + width` bytes.
    pub data: &'a [u8],
}

impl<'a> GrayImage<'a> {
    /// A tightly packed image (`stride == width`).
    pub fn new(width: u32, height: u32, data: &'a [u8]) -> Result<Self, VisionError> {
        let img = GrayImage {
            width,
            height,
            stride: width as usize,
            data,
        };
        img.check()?;
        Ok(img)
    }

    /// Check the dimensions against the buffer and the detector's limits.
    pub fn check(&self) -> Result<(), VisionError> {
        let (w, h) = (self.width, self.height);
        if w < MIN_IMAGE_SIDE || h < MIN_IMAGE_SIDE {
            return Err(VisionError::BadImage(format!(
                "{w}x{h} is smaller than the {MIN_IMAGE_SIDE} px minimum"
            )));
        }
        if w > i32::MAX as u32 || h > i32::MAX as u32 || self.stride > i32::MAX as usize {
            return Err(VisionError::BadImage(format!("{w}x{h} is too large")));
        }
        if self.stride < w as usize {
            return Err(VisionError::BadImage(format!(
                "stride {} is less than the width {w}",
                self.stride
            )));
        }
        let need = (h as usize - 1) * self.stride + w as usize;
        if self.data.len() < need {
            return Err(VisionError::BadImage(format!(
                "{w}x{h} (stride {}) needs {need} bytes, got {}",
                self.stride,
                self.data.len()
            )));
        }
        Ok(())
    }
}

/// One detected tag, in pixels of the image it was found in (distorted pixels; x right,
/// y down, pixel centres at integers as in OpenCV: the C library's half-pixel shift,
/// [`APRILTAG_PIXEL_OFFSET`], is removed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Tag id within the family.
    pub id: u32,
    /// Bit errors corrected to decode it.
    pub hamming: u32,
    /// Mean difference between the decoded bits' intensity and the threshold: higher
    /// is more certain (the main false-positive filter).
    pub decision_margin: f32,
    /// Corners of the detection square, counter-clockwise in the image starting at the
    /// tag's bottom-left: the order of [`super::tag::tag_corners`].
    pub corners: [Vector2<f64>; 4],
    /// The tag centre (the homography's image of the tag origin).
    pub center: Vector2<f64>,
}

impl Detection {
    /// Homography from tag coordinates ((-1,-1)..(1,1) across the detection square, x
    /// right, y down) to pixels, `H[2][2] = 1`; `corners[i]` is the image of
    /// (-1, 1), (1, 1), (1, -1), (-1, -1). Computed from the corners on demand (the
    /// pose path does not use it, so a frame does not pay for it); `None` for a
    /// degenerate quad.
    pub fn homography(&self) -> Option<Matrix3<f64>> {
        homography_from_corners(&self.corners)
    }
}

/// The AprilTag detector: a C `apriltag_detector_t` with one family attached.
pub struct Detector {
    /// Owned detector; destroyed in Drop, before `family`.
    td: NonNull<sys::apriltag_detector_t>,
    /// The family the detector references; outlives `td` (dropped after Drop::drop).
    family: Family,
    /// Settings it was built with (filters applied after the C call).
    params: DetectorParams,
    /// Scratch copy of the input when the C library would modify it in place (blur at
    /// decimate 1); reused across frames.
    scratch: Vec<u8>,
}

// SAFETY: see the module comment "Thread safety": the C objects are exclusively owned,
// hold no thread-affine state, and every call that touches them takes `&mut self`.
unsafe impl Send for Detector {}

impl Detector {
    /// Build a detector for `params`.
    pub fn new(params: &DetectorParams) -> Result<Detector, VisionError> {
        if params.max_hamming > MAX_HAMMING_LIMIT {
            return Err(VisionError::InvalidSetting(format!(
                "max_hamming {} exceeds {MAX_HAMMING_LIMIT}",
                params.max_hamming
            )));
        }
        let family = Family::new(params.family)?;
        // SAFETY: no arguments; returns a new detector or null (checked).
        let td = unsafe { sys::apriltag_detector_create() };
        let td = NonNull::new(td).ok_or(VisionError::NullFromC("apriltag_detector_create"))?;
        let det = Detector {
            td,
            family,
            params: *params,
            scratch: Vec::new(),
        };
        // SAFETY: `td` and the family are valid; the family is fresh (its quick-decode
        // `impl` is null, which the C code asserts) and outlives the detector; we hold
        // the only pointers, so writing the plain settings fields races with nothing.
        unsafe {
            let t = det.td.as_ptr();
            (*t).quad_decimate = params.quad_decimate;
            (*t).quad_sigma = params.quad_sigma;
            (*t).nthreads = params.nthreads.min(i32::MAX as u32) as i32;
            (*t).refine_edges = params.refine_edges;
            (*t).decode_sharpening = params.decode_sharpening;
            (*t).debug = false;
            sys::apriltag_detector_add_family_bits(
                t,
                det.family.ptr.as_ptr(),
                params.max_hamming as i32,
            );
        }
        Ok(det)
    }

    /// The settings it was built with.
    pub fn params(&self) -> &DetectorParams {
        &self.params
    }

    /// Layout facts of the detector's family.
    pub fn family_info(&self) -> FamilyInfo {
        self.family.info()
    }

    /// True when the C library would write into its input (a blur or sharpen at
    /// decimate 1 is done in place on the caller's image); such frames are copied into
    /// `scratch` first, every other call works on the caller's buffer directly.
    fn modifies_input(&self) -> bool {
        self.params.quad_sigma != 0.0 && self.params.quad_decimate <= 1.0
    }

    /// The C detector on `img`; the detections it returns, owned by the guard.
    fn run_c(&mut self, img: &GrayImage<'_>) -> Result<DetectionsGuard, VisionError> {
        img.check()?;
        let need = (img.height as usize - 1) * img.stride + img.width as usize;
        let buf: *mut u8 = if self.modifies_input() {
            self.scratch.clear();
            self.scratch.extend_from_slice(&img.data[..need]);
            self.scratch.as_mut_ptr()
        } else {
            // The C API takes a mutable pointer but, in this configuration, only reads
            // through it (checked in apriltag.c: without blur at decimate 1 the input is
            // only decimated/copied/sampled).
            img.data.as_ptr().cast_mut()
        };
        let mut im = sys::image_u8_t {
            width: img.width as i32,
            height: img.height as i32,
            stride: img.stride as i32,
            buf,
        };
        // SAFETY: `td` is a valid detector with a family attached; `im` describes a
        // buffer of at least `need` bytes (checked by `img.check()`) that stays alive and
        // unaliased by writers for the whole call (borrowed `img`, or our scratch). It is
        // written only in the scratch case. The result is a new zarray we own.
        let za = unsafe { sys::apriltag_detector_detect(self.td.as_ptr(), &mut im) };
        let za = NonNull::new(za).ok_or(VisionError::NullFromC("apriltag_detector_detect"))?;
        Ok(DetectionsGuard(za))
    }

    /// The bare C call, for benchmarks: detect, count, free; none of the filtering and
    /// copying of [`Detector::detect`].
    pub fn detect_count(&mut self, img: &GrayImage<'_>) -> Result<usize, VisionError> {
        let guard = self.run_c(img)?;
        // SAFETY: a valid zarray until `guard` drops.
        let n = unsafe { guard.0.as_ref().size };
        Ok(n.max(0) as usize)
    }

    /// Detect tags in `img`. Detections above `max_hamming` or below
    /// `min_decision_margin` are dropped. The image is read in place (no copy) except in
    /// the blur-at-full-resolution case explained on `modifies_input`.
    pub fn detect(&mut self, img: &GrayImage<'_>) -> Result<Vec<Detection>, VisionError> {
        let mut out = Vec::new();
        self.detect_into(img, &mut out)?;
        Ok(out)
    }

    /// [`Detector::detect`] into `out` (cleared first), reusing its allocation.
    pub fn detect_into(
        &mut self,
        img: &GrayImage<'_>,
        out: &mut Vec<Detection>,
    ) -> Result<(), VisionError> {
        out.clear();
        let guard = self.run_c(img)?;
        // SAFETY: `za` is a valid zarray of `apriltag_detection_t*` until `guard` drops.
        let (n, el_sz, data) = unsafe {
            let z = guard.0.as_ref();
            (z.size, z.el_sz, z.data)
        };
        if n > 0 && (data.is_null() || el_sz != std::mem::size_of::<*mut u8>()) {
            return Err(VisionError::NullFromC("apriltag_detector_detect (zarray)"));
        }
        out.reserve(n.max(0) as usize);
        for i in 0..n.max(0) as usize {
            // SAFETY: `i < size`, each element is a pointer-sized `apriltag_detection_t*`
            // (checked `el_sz`), valid until `guard` frees them all.
            let d = unsafe { *(data as *const *const sys::apriltag_detection_t).add(i) };
            // SAFETY: non-null elements point to detections valid until `guard` drops.
            let Some(d) = (unsafe { d.as_ref() }) else {
                continue;
            };
            if d.id < 0 || d.hamming < 0 || d.hamming as u32 > self.params.max_hamming {
                continue;
            }
            if d.decision_margin.is_nan() || d.decision_margin < self.params.min_decision_margin {
                continue;
            }
            let corners =
                d.p.map(|p| Vector2::new(p[0], p[1]) - Vector2::repeat(APRILTAG_PIXEL_OFFSET));
            out.push(Detection {
                id: d.id as u32,
                hamming: d.hamming as u32,
                decision_margin: d.decision_margin,
                corners,
                center: Vector2::new(d.c[0], d.c[1]) - Vector2::repeat(APRILTAG_PIXEL_OFFSET),
            });
        }
        Ok(())
    }
}

impl Drop for Detector {
    fn drop(&mut self) {
        // SAFETY: `td` came from `apriltag_detector_create` and is destroyed once, here;
        // this also joins its worker threads and frees its quick-decode tables. The family
        // is destroyed afterwards when the `family` field drops.
        unsafe { sys::apriltag_detector_destroy(self.td.as_ptr()) }
    }
}

/// Frees a detections zarray and every detection in it.
struct DetectionsGuard(NonNull<sys::zarray_t>);

impl Drop for DetectionsGuard {
    fn drop(&mut self) {
        // SAFETY: the zarray came from `apriltag_detector_detect`; this frees each
        // detection (and its homography) and the array, exactly once.
        unsafe { sys::apriltag_detections_destroy(self.0.as_ptr()) }
    }
}

/// The homography taking tag coordinates (-1, 1), (1, 1), (1, -1), (-1, -1) to the four
/// corners (the correspondence the C library uses to place them), normalized so that
/// `H[2][2] = 1`. `None` for a degenerate quad.
pub fn homography_from_corners(p: &[Vector2<f64>; 4]) -> Option<Matrix3<f64>> {
    let tag = [
        Vector2::new(-1.0, 1.0),
        Vector2::new(1.0, 1.0),
        Vector2::new(1.0, -1.0),
        Vector2::new(-1.0, -1.0),
    ];
    super::tag::homography_4pt(&tag, p)
}

/// A 3x3 `matd_t` in libapriltag 3.3's layout (dimensions, then the data inline).
#[repr(C)]
struct Matd3 {
    /// Rows (3).
    nrows: u32,
    /// Columns (3).
    ncols: u32,
    /// Row-major entries.
    data: [f64; 9],
}

/// A `matd_t` allocated by the C library (3.3 layout: one allocation), freed with `free`.
struct CMatd(*mut sys::matd_t);

impl CMatd {
    /// The first `n` entries, if the matrix has exactly `n` of them.
    fn entries(&self, n: usize) -> Option<Vec<f64>> {
        let m = self.0.cast::<u32>();
        if m.is_null() {
            return None;
        }
        // SAFETY: a non-null matd from libapriltag 3.3 starts with two u32 dimensions.
        let (rows, cols) = unsafe { (*m, *m.add(1)) };
        if (rows as usize) * (cols as usize) != n {
            return None;
        }
        // SAFETY: in the 3.3 layout `n` doubles follow the 8-byte header in the same
        // allocation (offset 8 keeps f64 alignment).
        let data =
            unsafe { std::slice::from_raw_parts(self.0.cast::<u8>().add(8).cast::<f64>(), n) };
        Some(data.to_vec())
    }
}

impl Drop for CMatd {
    fn drop(&mut self) {
        if !self.0.is_null() {
            // SAFETY: allocated by libapriltag's `matd_create` (one calloc in 3.3); this is
            // `matd_destroy`, which Debian's build does not export. Freed once.
            unsafe { free(self.0.cast()) }
        }
    }
}

/// The tag pose by the C library's `estimate_tag_pose` (homography + orthogonal
/// iteration), for comparison with the OpenCV IPPE path in benches and tests.
/// Returns the rotation and translation of the tag (apriltag frame: x right, y down,
/// z into the tag) in the undistorted camera frame, and the object-space error.
/// `det` corners must be undistorted pixels (the C code assumes a pinhole).
pub fn estimate_tag_pose_c(
    det: &Detection,
    tag_size: f64,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
) -> Result<(Rotation3<f64>, Vector3<f64>, f64), VisionError> {
    let h = det
        .homography()
        .ok_or_else(|| VisionError::BadImage(format!("degenerate tag quad {:?}", det.corners)))?;
    let mut hm = Matd3 {
        nrows: 3,
        ncols: 3,
        data: [
            h[(0, 0)],
            h[(0, 1)],
            h[(0, 2)],
            h[(1, 0)],
            h[(1, 1)],
            h[(1, 2)],
            h[(2, 0)],
            h[(2, 1)],
            h[(2, 2)],
        ],
    };
    let mut cdet = sys::apriltag_detection_t {
        family: std::ptr::null_mut(),
        id: det.id as i32,
        hamming: det.hamming as i32,
        decision_margin: det.decision_margin,
        H: (&mut hm as *mut Matd3).cast(),
        c: [det.center.x, det.center.y],
        p: det.corners.map(|c| [c.x, c.y]),
    };
    let mut info = sys::apriltag_detection_info_t {
        det: &mut cdet,
        tagsize: tag_size,
        fx,
        fy,
        cx,
        cy,
    };
    let mut pose = sys::apriltag_pose_t {
        R: std::ptr::null_mut(),
        t: std::ptr::null_mut(),
    };
    // SAFETY: `info` points at a complete detection whose `H` is a 3x3 matrix in the
    // library's own (3.3) layout, alive on our stack for the call; the pose code reads
    // `H`, `p` and `c` only (`family` is unused) and allocates `pose.R` and `pose.t`,
    // which the `CMatd` guards free.
    let err = unsafe { sys::estimate_tag_pose(&mut info, &mut pose) };
    let r = CMatd(pose.R);
    let t = CMatd(pose.t);
    let rot = r
        .entries(9)
        .ok_or(VisionError::NullFromC("estimate_tag_pose (R)"))?;
    let trans = t
        .entries(3)
        .ok_or(VisionError::NullFromC("estimate_tag_pose (t)"))?;
    Ok((
        Rotation3::from_matrix(&Matrix3::from_row_slice(&rot)),
        Vector3::new(trans[0], trans[1], trans[2]),
        err,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_the_system_headers() {
        // Sizes of libapriltag 3.3 on 64-bit Linux (x86_64 and aarch64).
        assert_eq!(std::mem::size_of::<sys::apriltag_detection_t>(), 112);
        assert_eq!(std::mem::size_of::<sys::image_u8_t>(), 24);
        assert_eq!(std::mem::size_of::<sys::zarray_t>(), 24);
        assert_eq!(std::mem::size_of::<sys::apriltag_family_t>(), 72);
    }

    #[test]
    fn family_facts() {
        let i = family_info(TagFamily::Tag36h11).unwrap();
        assert_eq!((i.ncodes, i.total_width, i.width_at_border), (587, 10, 8));
        let i = family_info(TagFamily::Tag25h9).unwrap();
        assert_eq!((i.total_width, i.width_at_border), (9, 7));
        let i = family_info(TagFamily::TagStandard41h12).unwrap();
        assert_eq!((i.total_width, i.width_at_border), (9, 5));
    }

    #[test]
    fn bitmap_has_white_border_and_black_square() {
        let (info, px) = tag_bitmap(TagFamily::Tag36h11, 0).unwrap();
        let w = info.total_width as usize;
        assert_eq!(px.len(), w * w);
        for i in 0..w {
            for &(r, c) in &[(0, i), (w - 1, i), (i, 0), (i, w - 1)] {
                assert_eq!(px[r * w + c], 255, "white border at {r},{c}");
            }
        }
        for i in 1..w - 1 {
            for &(r, c) in &[(1, i), (w - 2, i), (i, 1), (i, w - 2)] {
                assert_eq!(px[r * w + c], 0, "black ring at {r},{c}");
            }
        }
        assert!(matches!(
            tag_bitmap(TagFamily::Tag36h11, 587),
            Err(VisionError::TagIdOutOfRange { id: 587, .. })
        ));
    }

    #[test]
    fn rejects_bad_images() {
        let mut d = Detector::new(&DetectorParams::default()).unwrap();
        let small = vec![0u8; 16 * 16];
        assert!(GrayImage::new(16, 16, &small).is_err());
        let short = vec![0u8; 100];
        assert!(GrayImage::new(64, 64, &short).is_err());
        let img = GrayImage {
            width: 64,
            height: 64,
            stride: 32,
            data: &short,
        };
        assert!(d.detect(&img).is_err());
        let blank = vec![128u8; 64 * 64];
        let img = GrayImage::new(64, 64, &blank).unwrap();
        assert!(d.detect(&img).unwrap().is_empty());
    }

    #[test]
    fn blur_at_full_resolution_leaves_the_input_untouched() {
        let params = DetectorParams {
            quad_decimate: 1.0,
            quad_sigma: 0.8,
            ..DetectorParams::default()
        };
        let mut d = Detector::new(&params).unwrap();
        let mut px: Vec<u8> = (0..128 * 128).map(|i| ((i * 37) % 251) as u8).collect();
        px[5000] = 0;
        let before = px.clone();
        let img = GrayImage::new(128, 128, &px).unwrap();
        let _ = d.detect(&img).unwrap();
        assert_eq!(px, before);
    }
}
