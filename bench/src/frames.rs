//! Deterministic synthetic camera frames (512×512, Habitat's VLN-CE resolution) so benchmarks need
//! no files: a floor/wall gradient with a few coloured boxes that move with the frame index.

use image::{Rgb, RgbImage};

pub fn frame(index: usize) -> RgbImage {
    let shift = (index * 37) as u32;
    RgbImage::from_fn(512, 512, |x, y| {
        let floor = y > 300;
        let base = if floor {
            [90 + (y / 8) as u8, 80, 70]
        } else {
            [200 - (y / 4) as u8, 200, 210]
        };
        let in_box = |cx: u32, cy: u32, r: u32| x.abs_diff(cx) < r && y.abs_diff(cy) < r;
        if in_box((100 + shift) % 512, 280, 40) {
            Rgb([200, 40, 40])
        } else if in_box((380 + 2 * shift) % 512, 250, 60) {
            Rgb([40, 160, 60])
        } else {
            Rgb(base)
        }
    })
}

/// A real R2R instruction (val_seen), the length NaVILA sees in evaluation.
pub const INSTRUCTION: &str = "Walk down the stairs, turn right, and walk towards place with a rug. Wait near the bench and piano along the right side of the wall.";
