//! Object crops: the pixels of one object id in a segmentation, its bbox, and a 32x32 crop.
//!
//! Images are CHW u8 (channel order R, G, B) because that is what the env returns
//! (`obs["rgb"][view]` is `(3, 128, 256)`); `RgbImage::from_hwc` converts HWC data for callers
//! that hold it. The resize reproduces OpenCV's `cv2.resize(img, (32, 32), INTER_AREA)` on u8
//! bit for bit (checked against a fixture made with OpenCV 4.14 and 5.1, which agree):
//! * side == 32: copy;
//! * side an integer multiple of 32: block mean; factor 2 rounds `(sum + 2) >> 2`, larger factors
//!   round `sum * (1/area)` in f32 to nearest, ties to even;
//! * other downscales: fractional pixel-area weights accumulated in f32 in OpenCV's order,
//!   rounded to nearest, ties to even;
//! * upscales: bilinear with "area" coefficients in 11-bit fixed point, and the vertical pass
//!   rounded the way OpenCV's vectorised u8 kernel does it (see `vertical_u8`).

use super::{CROP_LEN, CROP_SIZE};

/// Errors of image shapes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CropError {
    #[error("rgb data has {got} bytes, expected 3 x {height} x {width} = {}", 3 * height * width)]
    RgbSize {
        got: usize,
        height: usize,
        width: usize,
    },
    #[error("segm data has {got} bytes, expected {height} x {width} = {}", height * width)]
    SegmSize {
        got: usize,
        height: usize,
        width: usize,
    },
    #[error("rgb is {rgb_h}x{rgb_w} but segm is {segm_h}x{segm_w}")]
    ShapeMismatch {
        rgb_h: usize,
        rgb_w: usize,
        segm_h: usize,
        segm_w: usize,
    },
}

/// An RGB image, CHW u8.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    data: Vec<u8>,
    height: usize,
    width: usize,
}

impl RgbImage {
    /// From CHW bytes (what the env gives).
    pub fn from_chw(data: Vec<u8>, height: usize, width: usize) -> Result<Self, CropError> {
        if data.len() != 3 * height * width {
            return Err(CropError::RgbSize {
                got: data.len(),
                height,
                width,
            });
        }
        Ok(Self {
            data,
            height,
            width,
        })
    }

    /// From HWC bytes, transposed to CHW.
    pub fn from_hwc(data: &[u8], height: usize, width: usize) -> Result<Self, CropError> {
        if data.len() != 3 * height * width {
            return Err(CropError::RgbSize {
                got: data.len(),
                height,
                width,
            });
        }
        let mut chw = vec![0u8; data.len()];
        for y in 0..height {
            for x in 0..width {
                for c in 0..3 {
                    chw[(c * height + y) * width + x] = data[(y * width + x) * 3 + c];
                }
            }
        }
        Ok(Self {
            data: chw,
            height,
            width,
        })
    }

    /// All zero (black) image.
    pub fn zeros(height: usize, width: usize) -> Self {
        Self {
            data: vec![0; 3 * height * width],
            height,
            width,
        }
    }

    pub fn height(&self) -> usize {
        self.height
    }
    pub fn width(&self) -> usize {
        self.width
    }
    /// CHW bytes.
    pub fn data(&self) -> &[u8] {
        &self.data
    }
    pub fn get(&self, c: usize, y: usize, x: usize) -> u8 {
        self.data[(c * self.height + y) * self.width + x]
    }
}

/// A segmentation image, HW u8 (pybullet body ids, low 8 bits).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SegmImage {
    data: Vec<u8>,
    height: usize,
    width: usize,
}

impl SegmImage {
    pub fn new(data: Vec<u8>, height: usize, width: usize) -> Result<Self, CropError> {
        if data.len() != height * width {
            return Err(CropError::SegmSize {
                got: data.len(),
                height,
                width,
            });
        }
        Ok(Self {
            data,
            height,
            width,
        })
    }
    /// Every pixel `value`.
    pub fn filled(value: u8, height: usize, width: usize) -> Self {
        Self {
            data: vec![value; height * width],
            height,
            width,
        }
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn width(&self) -> usize {
        self.width
    }
    pub fn data(&self) -> &[u8] {
        &self.data
    }
    pub fn get(&self, y: usize, x: usize) -> u8 {
        self.data[y * self.width + x]
    }
}

/// One present object: crop (CHW u8, `CROP_LEN` bytes) and bbox `[x_center, y_center, h, w]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjectCrop {
    pub crop: Vec<u8>,
    pub bbox: [i64; 4],
}

/// Pixel extent of `obj_id` in `segm`: `(xmin, xmax, ymin, ymax)`, or `None` under 2 pixels.
pub fn object_extent(segm: &SegmImage, obj_id: i64) -> Option<(usize, usize, usize, usize)> {
    // Ids outside u8 cannot appear in a u8 segmentation.
    let id = u8::try_from(obj_id).ok()?;
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (usize::MAX, 0, usize::MAX, 0);
    let mut count = 0usize;
    for y in 0..segm.height {
        let row = &segm.data[y * segm.width..(y + 1) * segm.width];
        for (x, v) in row.iter().enumerate() {
            if *v == id {
                count += 1;
                xmin = xmin.min(x);
                xmax = xmax.max(x);
                ymin = ymin.min(y);
                ymax = ymax.max(y);
            }
        }
    }
    (count >= 2).then_some((xmin, xmax, ymin, ymax))
}

/// The crop rule of the spec for one object in one view; `None` when it is absent
/// (fewer than 2 pixels).
pub fn extract_object(
    rgb: &RgbImage,
    segm: &SegmImage,
    obj_id: i64,
) -> Result<Option<ObjectCrop>, CropError> {
    if rgb.height != segm.height || rgb.width != segm.width {
        return Err(CropError::ShapeMismatch {
            rgb_h: rgb.height,
            rgb_w: rgb.width,
            segm_h: segm.height,
            segm_w: segm.width,
        });
    }
    let Some((xmin, xmax, ymin, ymax)) = object_extent(segm, obj_id) else {
        return Ok(None);
    };
    // (xmin + xmax) / 2 truncated, as Python's int() on a non-negative float.
    let bbox = [
        ((xmin + xmax) / 2) as i64,
        ((ymin + ymax) / 2) as i64,
        (ymax - ymin) as i64,
        (xmax - xmin) as i64,
    ];
    let (h, w) = (ymax - ymin + 1, xmax - xmin + 1);
    let side = h.max(w);
    let diff = side - h.min(w);
    let before = diff / 2;
    let (oy, ox) = if h > w { (0, before) } else { (before, 0) };
    let mut square = vec![0u8; 3 * side * side];
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                square[(c * side + y + oy) * side + x + ox] = rgb.get(c, ymin + y, xmin + x);
            }
        }
    }
    let crop = resize_area_chw(&square, 3, side, side, CROP_SIZE, CROP_SIZE);
    debug_assert_eq!(crop.len(), CROP_LEN);
    Ok(Some(ObjectCrop { crop, bbox }))
}

/// OpenCV `INTER_AREA` resize of planar u8 data (`channels` planes of `sh` x `sw`) to `dh` x `dw`.
/// Channels are independent in OpenCV too, so planar and interleaved give the same numbers.
/// Bit-exactness is verified for 3-channel 32x32 outputs (the crop size); for upscales to other
/// widths OpenCV finishes rows that are not a multiple of its vector width with an exactly
/// rounded scalar loop, which this does not model.
pub fn resize_area_chw(
    src: &[u8],
    channels: usize,
    sh: usize,
    sw: usize,
    dh: usize,
    dw: usize,
) -> Vec<u8> {
    assert_eq!(src.len(), channels * sh * sw, "resize input size");
    assert!(
        sh > 0 && sw > 0 && dh > 0 && dw > 0,
        "resize to or from an empty image"
    );
    let mut out = Vec::with_capacity(channels * dh * dw);
    for c in 0..channels {
        let plane = &src[c * sh * sw..(c + 1) * sh * sw];
        out.extend(resize_area_plane(plane, sh, sw, dh, dw));
    }
    out
}

fn resize_area_plane(src: &[u8], sh: usize, sw: usize, dh: usize, dw: usize) -> Vec<u8> {
    if sh == dh && sw == dw {
        return src.to_vec();
    }
    // OpenCV computes inverse scales as dst/src and scales as their reciprocals, in f64.
    let inv_x = dw as f64 / sw as f64;
    let inv_y = dh as f64 / sh as f64;
    let (scale_x, scale_y) = (1.0 / inv_x, 1.0 / inv_y);
    if scale_x >= 1.0 && scale_y >= 1.0 {
        let (ix, iy) = (scale_x.round() as i64, scale_y.round() as i64);
        let fast = (scale_x - ix as f64).abs() < f64::EPSILON
            && (scale_y - iy as f64).abs() < f64::EPSILON;
        if fast {
            area_fast(src, sw, dh, dw, ix as usize, iy as usize)
        } else {
            area_fractional(src, sh, sw, dh, dw, scale_x, scale_y)
        }
    } else {
        area_upscale(src, sh, sw, dh, dw, scale_x, scale_y, inv_x, inv_y)
    }
}

/// Round to nearest, ties to even, then saturate to u8 (OpenCV's `saturate_cast<uchar>(float)`).
fn round_u8(v: f32) -> u8 {
    v.round_ties_even().clamp(0.0, 255.0) as u8
}

/// Integer shrink factor: block means.
fn area_fast(src: &[u8], sw: usize, dh: usize, dw: usize, sx: usize, sy: usize) -> Vec<u8> {
    let area = sx * sy;
    let scale = 1.0f32 / area as f32;
    let mut out = vec![0u8; dh * dw];
    for dy in 0..dh {
        for dx in 0..dw {
            let mut sum = 0u32;
            for y in 0..sy {
                let row = (dy * sy + y) * sw + dx * sx;
                sum += src[row..row + sx].iter().map(|v| *v as u32).sum::<u32>();
            }
            out[dy * dw + dx] = if sx == 2 && sy == 2 {
                // OpenCV's dedicated 2x2 kernel rounds half up.
                ((sum + 2) >> 2) as u8
            } else {
                round_u8(sum as f32 * scale)
            };
        }
    }
    out
}

/// One (destination index, source index, weight) entry of OpenCV's area table.
struct AreaTap {
    di: usize,
    si: usize,
    alpha: f32,
}

/// Source pixels overlapping each destination cell and the overlap fraction, in f64 then f32.
fn area_taps(ssize: usize, dsize: usize, scale: f64) -> Vec<AreaTap> {
    let mut tab = Vec::with_capacity(ssize * 2);
    for dx in 0..dsize {
        let fsx1 = dx as f64 * scale;
        let fsx2 = fsx1 + scale;
        let cell = scale.min(ssize as f64 - fsx1);
        let mut sx2 = fsx2.floor() as i64;
        sx2 = sx2.min(ssize as i64 - 1);
        let sx1 = (fsx1.ceil() as i64).min(sx2);
        if sx1 as f64 - fsx1 > 1e-3 {
            tab.push(AreaTap {
                di: dx,
                si: (sx1 - 1) as usize,
                alpha: ((sx1 as f64 - fsx1) / cell) as f32,
            });
        }
        for sx in sx1..sx2 {
            tab.push(AreaTap {
                di: dx,
                si: sx as usize,
                alpha: (1.0 / cell) as f32,
            });
        }
        if fsx2 - sx2 as f64 > 1e-3 {
            tab.push(AreaTap {
                di: dx,
                si: sx2 as usize,
                alpha: ((fsx2 - sx2 as f64).min(1.0).min(cell) / cell) as f32,
            });
        }
    }
    tab
}

/// Non-integer shrink: weighted sums in f32, accumulated in OpenCV's order.
fn area_fractional(
    src: &[u8],
    sh: usize,
    sw: usize,
    dh: usize,
    dw: usize,
    scale_x: f64,
    scale_y: f64,
) -> Vec<u8> {
    let xtab = area_taps(sw, dw, scale_x);
    let ytab = area_taps(sh, dh, scale_y);
    let mut out = vec![0u8; dh * dw];
    let mut buf = vec![0f32; dw];
    let mut sum = vec![0f32; dw];
    let mut cur_dy = ytab[0].di;
    for t in &ytab {
        let row = &src[t.si * sw..(t.si + 1) * sw];
        buf.iter_mut().for_each(|b| *b = 0.0);
        for x in &xtab {
            buf[x.di] += row[x.si] as f32 * x.alpha;
        }
        if t.di != cur_dy {
            for dx in 0..dw {
                out[cur_dy * dw + dx] = round_u8(sum[dx]);
                sum[dx] = t.alpha * buf[dx];
            }
            cur_dy = t.di;
        } else {
            for dx in 0..dw {
                sum[dx] += t.alpha * buf[dx];
            }
        }
    }
    for dx in 0..dw {
        out[cur_dy * dw + dx] = round_u8(sum[dx]);
    }
    out
}

/// 11-bit fixed-point coefficient scale of OpenCV's u8 bilinear kernels.
const COEF_SCALE: f32 = 2048.0;

/// Source index and fixed-point weights per destination index for an "area" upscale.
/// Returns `(offset, [w0, w1], clamp_right)`; past the right edge OpenCV copies the last pixel.
fn upscale_coeffs(
    ssize: usize,
    dsize: usize,
    scale: f64,
    inv: f64,
) -> Vec<(usize, [i32; 2], bool)> {
    (0..dsize)
        .map(|d| {
            let mut s = (d as f64 * scale).floor() as i64;
            let f = ((d + 1) as f64 - (s + 1) as f64 * inv) as f32;
            let mut f = if f <= 0.0 { 0.0 } else { f - f.floor() };
            let mut edge = false;
            if s < 0 {
                f = 0.0;
                s = 0;
            }
            if s + 1 >= ssize as i64 {
                edge = true;
                if s >= ssize as i64 - 1 {
                    f = 0.0;
                    s = ssize as i64 - 1;
                }
            }
            let w0 = ((1.0 - f) * COEF_SCALE).round_ties_even() as i32;
            let w1 = (f * COEF_SCALE).round_ties_even() as i32;
            (s as usize, [w0, w1], edge)
        })
        .collect()
}

/// Vertical blend of two horizontally resized rows (values scaled by 2048) with weights
/// `b0`, `b1` (also scaled by 2048). OpenCV's vectorised u8 kernel drops the low 4 bits of each
/// row, keeps the high half of each 16x16-bit product, then rounds off 2 more bits; it covers
/// every lane when the row width (32 x 3 channels) is a multiple of the vector width, which is
/// the case here, so this (not the exact `(s0*b0 + s1*b1 + 2^21) >> 22`) is what cv2 returns.
fn vertical_u8(s0: i32, s1: i32, b0: i32, b1: i32) -> u8 {
    let p0 = ((s0 >> 4) * b0) >> 16;
    let p1 = ((s1 >> 4) * b1) >> 16;
    ((p0 + p1 + 2) >> 2).clamp(0, 255) as u8
}

#[allow(clippy::too_many_arguments)]
fn area_upscale(
    src: &[u8],
    sh: usize,
    sw: usize,
    dh: usize,
    dw: usize,
    scale_x: f64,
    scale_y: f64,
    inv_x: f64,
    inv_y: f64,
) -> Vec<u8> {
    let xc = upscale_coeffs(sw, dw, scale_x, inv_x);
    let yc = upscale_coeffs(sh, dh, scale_y, inv_y);
    // Once a column reaches the right edge, every later one copies the last pixel.
    let xmax = xc.iter().position(|c| c.2).unwrap_or(dw);
    let hrow = |y: usize| -> Vec<i32> {
        let row = &src[y * sw..(y + 1) * sw];
        xc.iter()
            .enumerate()
            .map(|(dx, (s, w, _))| {
                if dx < xmax {
                    row[*s] as i32 * w[0] + row[*s + 1] as i32 * w[1]
                } else {
                    row[*s] as i32 * COEF_SCALE as i32
                }
            })
            .collect()
    };
    let mut out = vec![0u8; dh * dw];
    for (dy, (sy, b, _)) in yc.iter().enumerate() {
        // Rows below the image are clamped to the last one (the weight there is 0 anyway).
        let r0 = hrow((*sy).min(sh - 1));
        let r1 = hrow((*sy + 1).min(sh - 1));
        for dx in 0..dw {
            out[dy * dw + dx] = vertical_u8(r0[dx], r1[dx], b[0], b[1]);
        }
    }
    out
}

/// Deterministic test input shared with `tests/fixtures/gen_resize_fixture.py`: a
/// `(size, size, 3)` HWC image of the given kind from xorshift32.
#[cfg(test)]
pub(crate) fn fixture_input(size: usize, kind: &str, seed: u32) -> Vec<u8> {
    let mut g = XorShift(seed.max(1));
    let mut img = vec![0u8; size * size * 3];
    for y in 0..size {
        for x in 0..size {
            for c in 0..3 {
                img[(y * size + x) * 3 + c] = match kind {
                    "noise" => g.next_byte(),
                    "gradient" => ((x * 7 + y * 13 + c * 50) % 256) as u8,
                    _ => (((x / 3 + y / 5 + c) % 4) * 85) as u8,
                };
            }
        }
    }
    img
}

#[cfg(test)]
pub(crate) struct XorShift(pub u32);

#[cfg(test)]
impl XorShift {
    pub(crate) fn next_byte(&mut self) -> u8 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        self.0 = x;
        (x >> 24) as u8
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use safetensors::SafeTensors;

    const FIXTURE: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/resize_area_cv2.safetensors"
    );

    fn hwc_to_chw(hwc: &[u8], h: usize, w: usize) -> Vec<u8> {
        RgbImage::from_hwc(hwc, h, w).unwrap().data
    }

    #[test]
    fn resize_matches_opencv_fixture() {
        let bytes = std::fs::read(FIXTURE).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut checked = 0;
        let mut failures = Vec::new();
        for name in st.names() {
            let parts: Vec<&str> = name.split('.').collect();
            if parts[0] != "resize" {
                continue;
            }
            let size: usize = parts[1].parse().unwrap();
            let seed: u32 = parts[3].parse().unwrap();
            let input = fixture_input(size, parts[2], seed);
            let got = resize_area_chw(&hwc_to_chw(&input, size, size), 3, size, size, 32, 32);
            let want = hwc_to_chw(st.tensor(name).unwrap().data(), 32, 32);
            let bad = got.iter().zip(&want).filter(|(a, b)| a != b).count();
            if bad > 0 {
                failures.push(format!("{name}: {bad} of {} values differ", want.len()));
            }
            checked += 1;
        }
        assert!(checked >= 100, "only {checked} resize cases in the fixture");
        assert!(failures.is_empty(), "{failures:#?}");
    }

    /// Every side 1..=160 (noise), compared through sha256 of OpenCV's HWC output.
    #[test]
    fn resize_matches_opencv_hashes_for_every_side() {
        use sha2::{Digest, Sha256};
        let bytes = std::fs::read(FIXTURE).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut checked = 0;
        let mut failures = Vec::new();
        for name in st.names() {
            let parts: Vec<&str> = name.split('.').collect();
            if parts[0] != "sha" {
                continue;
            }
            let size: usize = parts[1].parse().unwrap();
            let seed: u32 = parts[3].parse().unwrap();
            let input = fixture_input(size, parts[2], seed);
            let chw = resize_area_chw(&hwc_to_chw(&input, size, size), 3, size, size, 32, 32);
            let mut hwc = vec![0u8; chw.len()];
            for c in 0..3 {
                for p in 0..32 * 32 {
                    hwc[p * 3 + c] = chw[c * 32 * 32 + p];
                }
            }
            if Sha256::digest(&hwc).as_slice() != st.tensor(name).unwrap().data() {
                failures.push(size);
            }
            checked += 1;
        }
        assert_eq!(checked, 160);
        assert!(
            failures.is_empty(),
            "sides that differ from OpenCV: {failures:?}"
        );
    }

    fn fixture_scene(seed: u32) -> (RgbImage, SegmImage) {
        let mut g = XorShift(seed);
        let mut rgb = vec![0u8; 3 * 128 * 256];
        for v in rgb.iter_mut() {
            *v = g.next_byte();
        }
        let mut segm = vec![1u8; 128 * 256];
        for obj in 5u8..10 {
            let x0 = g.next_byte() as usize % 240;
            let y0 = g.next_byte() as usize % 112;
            let (mut w, mut h) = (
                1 + g.next_byte() as usize % 60,
                1 + g.next_byte() as usize % 40,
            );
            if obj == 9 {
                (w, h) = (1, 1);
            }
            for y in y0..(y0 + h).min(128) {
                for x in x0..(x0 + w).min(256) {
                    segm[y * 256 + x] = obj;
                }
            }
        }
        (
            RgbImage::from_chw(rgb, 128, 256).unwrap(),
            SegmImage::new(segm, 128, 256).unwrap(),
        )
    }

    #[test]
    fn crop_rule_matches_fixture_scenes() {
        let bytes = std::fs::read(FIXTURE).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut present = 0;
        for seed in [7u32, 8] {
            let (rgb, segm) = fixture_scene(seed);
            for obj in 5i64..11 {
                let got = extract_object(&rgb, &segm, obj).unwrap();
                if st.tensor(&format!("scene.{seed}.{obj}.absent")).is_ok() {
                    assert!(got.is_none(), "scene {seed} obj {obj} should be absent");
                    continue;
                }
                let got = got.unwrap_or_else(|| panic!("scene {seed} obj {obj} missing"));
                let crop = st.tensor(&format!("scene.{seed}.{obj}.crop")).unwrap();
                assert_eq!(got.crop, crop.data(), "scene {seed} obj {obj} crop");
                let bbox: Vec<i64> = st
                    .tensor(&format!("scene.{seed}.{obj}.bbox"))
                    .unwrap()
                    .data()
                    .chunks(8)
                    .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
                    .collect();
                assert_eq!(got.bbox.to_vec(), bbox, "scene {seed} obj {obj} bbox");
                present += 1;
            }
        }
        assert!(present >= 6, "{present}");
    }

    #[test]
    fn bbox_and_padding_by_hand() {
        // A 2-wide, 3-tall object at x 4..=5, y 1..=3 in an 8x8 image.
        let mut segm = vec![0u8; 64];
        for y in 1..=3 {
            for x in 4..=5 {
                segm[y * 8 + x] = 7;
            }
        }
        let segm = SegmImage::new(segm, 8, 8).unwrap();
        let rgb = RgbImage::from_chw(vec![200; 3 * 64], 8, 8).unwrap();
        let o = extract_object(&rgb, &segm, 7).unwrap().unwrap();
        assert_eq!(o.bbox, [4, 2, 2, 1]);
        // 3 tall, 2 wide: padded to 3x3 with 0 columns before and 1 after, so after upscaling
        // the left edge keeps the object's 200 and the right edge is the zero padding.
        assert_eq!(o.crop[0], 200);
        assert_eq!(o.crop[31], 0);
        assert!(extract_object(&rgb, &segm, 8).unwrap().is_none());
        assert!(extract_object(&rgb, &segm, 300).unwrap().is_none());
        let small = SegmImage::filled(0, 4, 4);
        assert!(matches!(
            extract_object(&rgb, &small, 0),
            Err(CropError::ShapeMismatch { .. })
        ));
    }

    #[test]
    fn hwc_and_chw_agree() {
        let hwc: Vec<u8> = (0..2 * 3 * 3).map(|v| v as u8).collect();
        let img = RgbImage::from_hwc(&hwc, 2, 3).unwrap();
        assert_eq!(img.get(0, 0, 0), 0);
        assert_eq!(img.get(1, 0, 0), 1);
        assert_eq!(img.get(2, 1, 2), 17);
        assert!(RgbImage::from_chw(vec![0; 5], 2, 3).is_err());
        assert!(SegmImage::new(vec![0; 5], 2, 3).is_err());
    }

    fn arb_scene() -> impl Strategy<Value = (RgbImage, SegmImage, u8)> {
        (1usize..40, 1usize..40).prop_flat_map(|(h, w)| {
            (
                prop::collection::vec(any::<u8>(), 3 * h * w),
                prop::collection::vec(0u8..4, h * w),
                0u8..4,
            )
                .prop_map(move |(rgb, segm, id)| {
                    (
                        RgbImage::from_chw(rgb, h, w).unwrap(),
                        SegmImage::new(segm, h, w).unwrap(),
                        id,
                    )
                })
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]

        #[test]
        fn crop_rule_properties((rgb, segm, id) in arb_scene()) {
            let n = segm.data().iter().filter(|v| **v == id).count();
            let got = extract_object(&rgb, &segm, id as i64).unwrap();
            prop_assert_eq!(got.is_some(), n >= 2);
            if let Some(o) = got {
                prop_assert_eq!(o.crop.len(), CROP_LEN);
                let [xc, yc, h, w] = o.bbox;
                let (xmin, xmax, ymin, ymax) = object_extent(&segm, id as i64).unwrap();
                prop_assert!(h >= 0 && w >= 0);
                prop_assert!(xc >= xmin as i64 && xc <= xmax as i64);
                prop_assert!(yc >= ymin as i64 && yc <= ymax as i64);
                prop_assert!((xmax as i64) < rgb.width() as i64 && (ymax as i64) < rgb.height() as i64);
                prop_assert_eq!(h, (ymax - ymin) as i64);
                prop_assert_eq!(w, (xmax - xmin) as i64);
            }
        }

        #[test]
        fn constant_images_stay_constant(
            side in 1usize..140, dst in 1usize..40, v in any::<u8>()
        ) {
            let src = vec![v; 3 * side * side];
            let out = resize_area_chw(&src, 3, side, side, dst, dst);
            prop_assert_eq!(out.len(), 3 * dst * dst);
            prop_assert!(out.iter().all(|x| *x == v), "side {} -> {}: {:?}", side, dst, &out[..4]);
        }

        #[test]
        fn resize_output_dims_and_range(
            sh in 1usize..70, sw in 1usize..70, dh in 1usize..40, dw in 1usize..40,
            seed in 1u32..u32::MAX,
        ) {
            let mut g = XorShift(seed);
            let src: Vec<u8> = (0..2 * sh * sw).map(|_| g.next_byte()).collect();
            let out = resize_area_chw(&src, 2, sh, sw, dh, dw);
            prop_assert_eq!(out.len(), 2 * dh * dw);
            // Area and bilinear weights are convex, so outputs stay within the input range.
            for c in 0..2 {
                let plane = &src[c * sh * sw..(c + 1) * sh * sw];
                let (lo, hi) = (*plane.iter().min().unwrap(), *plane.iter().max().unwrap());
                prop_assert!(out[c * dh * dw..(c + 1) * dh * dw].iter().all(|x| *x >= lo && *x <= hi));
            }
        }

        /// The crop is the padded square, so zero-padding shows up on the short side only.
        #[test]
        fn padding_goes_on_the_short_side(h in 4usize..30, w in 4usize..30) {
            let rgb = RgbImage::from_chw(vec![255; 3 * h * w], h, w).unwrap();
            let segm = SegmImage::filled(3, h, w);
            let o = extract_object(&rgb, &segm, 3).unwrap().unwrap();
            let px = |y: usize, x: usize| o.crop[y * 32 + x];
            // The centre of the crop is object, not padding.
            prop_assert_eq!(px(16, 16), 255);
            if h == w {
                prop_assert!(o.crop.iter().all(|v| *v == 255));
            } else if h > w && h - w >= 4 {
                prop_assert_eq!(px(16, 31), 0);
                prop_assert_eq!(px(0, 16), 255);
            } else if w > h && w - h >= 4 {
                prop_assert_eq!(px(31, 16), 0);
                prop_assert_eq!(px(16, 0), 255);
            }
        }
    }
}
