//! Evidence frames: the front view of an episode's first and last observation, as small PNGs
//! for the reports. Halved (2 x 2 box mean) to 128 x 64: enough to see where the objects went,
//! and a few kilobytes each, so a report can carry them inline.

use std::path::{Path, PathBuf};

use super::{EnvError, Observation, IMG_H, IMG_W};

/// The front-view rgb (CHW) of an episode's first and last observation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frames {
    pub first: Vec<u8>,
    pub last: Vec<u8>,
}

impl Frames {
    pub fn of(first: &Observation, last: &Observation) -> Self {
        Self {
            first: first.rgb[0].clone(),
            last: last.rgb[0].clone(),
        }
    }
}

/// Thumbnail size.
pub const THUMB_W: usize = IMG_W / 2;
pub const THUMB_H: usize = IMG_H / 2;

/// The two PNG files of an episode's frames in `dir`.
pub fn frame_paths(dir: &Path, task: &str, seed: u64) -> [PathBuf; 2] {
    ["first", "last"].map(|w| dir.join(format!("{task}-{seed}-{w}.png")))
}

/// A CHW rgb image (IMG_H x IMG_W) halved by 2 x 2 box means and encoded as an 8-bit RGB
/// PNG. The encoding is deterministic: the same pixels give the same bytes.
pub fn thumbnail_png(chw: &[u8]) -> Result<Vec<u8>, EnvError> {
    let plane = IMG_H * IMG_W;
    if chw.len() != 3 * plane {
        return Err(EnvError::Shape(format!(
            "frame of {} bytes, expected 3 x {IMG_H} x {IMG_W}",
            chw.len()
        )));
    }
    let mut rgb = Vec::with_capacity(3 * THUMB_W * THUMB_H);
    for y in 0..THUMB_H {
        for x in 0..THUMB_W {
            for c in 0..3 {
                let at = |dy: usize, dx: usize| {
                    chw[c * plane + (2 * y + dy) * IMG_W + 2 * x + dx] as u32
                };
                let sum = at(0, 0) + at(0, 1) + at(1, 0) + at(1, 1);
                rgb.push(((sum + 2) / 4) as u8);
            }
        }
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, THUMB_W as u32, THUMB_H as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::High);
        let mut w = enc
            .write_header()
            .map_err(|e| EnvError::Worker(format!("png: {e}")))?;
        w.write_image_data(&rgb)
            .map_err(|e| EnvError::Worker(format!("png: {e}")))?;
    }
    Ok(out)
}

/// Writes an episode's frames as its two PNG files (atomically, so a killed run leaves no
/// half image for a resumed one to reuse).
pub fn save_frames(dir: &Path, task: &str, seed: u64, f: &Frames) -> Result<(), EnvError> {
    std::fs::create_dir_all(dir)?;
    let paths = frame_paths(dir, task, seed);
    for (path, img) in paths.iter().zip([&f.first, &f.last]) {
        crate::common::files::write_atomic(path, &thumbnail_png(img)?)
            .map_err(|e| EnvError::Worker(format!("{}: {}", e.path.display(), e.source)))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thumbnails_are_box_means_and_decode_back() {
        let plane = IMG_H * IMG_W;
        let mut chw = vec![0u8; 3 * plane];
        // Red channel: a horizontal ramp; green: 10 and 13 alternating rows (mean 11.5 -> 12);
        // blue: 255.
        for y in 0..IMG_H {
            for x in 0..IMG_W {
                chw[y * IMG_W + x] = x as u8;
                chw[plane + y * IMG_W + x] = if y % 2 == 0 { 10 } else { 13 };
                chw[2 * plane + y * IMG_W + x] = 255;
            }
        }
        let png = thumbnail_png(&chw).unwrap();
        assert_eq!(png, thumbnail_png(&chw).unwrap(), "deterministic");
        let dec = png::Decoder::new(std::io::Cursor::new(png));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!(
            (info.width as usize, info.height as usize),
            (THUMB_W, THUMB_H)
        );
        for (x, px) in buf[..3 * THUMB_W].chunks(3).enumerate() {
            // (2x + 2x + 1) * 2 / 4 = 2x + 0.5, rounded half up.
            assert_eq!(px, [(2 * x + 1) as u8, 12, 255], "x = {x}");
        }
        assert!(thumbnail_png(&chw[1..]).is_err());
    }
}
