//! Frame preprocessing exactly as NaVILA's: RGB, a plain (aspect-ignoring) bicubic resize to the
//! tower's input size, then `(x/255 − 0.5)/0.5` per channel (`docs/conventions.md#image-preprocessing`).
//!
//! The resize re-implements Pillow's `Image.resize(…, BICUBIC)` (the filter NaVILA's preprocessing
//! runs through): a separable convolution with the a = −0.5 cubic kernel whose support widens with the
//! down-scale factor (antialiasing), fixed-point coefficients with 22 fractional bits, two separable
//! passes in Pillow's order, each rounded to 8 bits. The parity test checks it pixel for pixel against Pillow.

use std::io::Cursor;

use candle_core::{Device, Tensor};
use image::{ImageReader, RgbImage};

use crate::error::{ModelError, Result};

/// Limits applied before a frame is decoded (the header is read first, so a decompression bomb is
/// refused before any pixel memory is allocated).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageLimits {
    /// Largest accepted width in pixels. Default 4096.
    pub max_width: u32,
    /// Largest accepted height in pixels. Default 4096.
    pub max_height: u32,
}

impl Default for ImageLimits {
    fn default() -> Self {
        Self {
            max_width: 4096,
            max_height: 4096,
        }
    }
}

/// Decodes a PNG or JPEG into 8-bit RGB (alpha dropped, grey replicated, as Pillow's `convert("RGB")`).
pub fn decode_image(bytes: &[u8], limits: &ImageLimits) -> Result<RgbImage> {
    let reader = || {
        ImageReader::new(Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| ModelError::Image(format!("cannot read image header: {e}")))
    };
    let format = reader()?
        .format()
        .ok_or_else(|| ModelError::Image("not a PNG or JPEG image".into()))?;
    if !matches!(format, image::ImageFormat::Png | image::ImageFormat::Jpeg) {
        return Err(ModelError::Image(format!(
            "unsupported image format {format:?} (PNG or JPEG)"
        )));
    }
    let (width, height) = reader()?
        .into_dimensions()
        .map_err(|e| ModelError::Image(format!("cannot read image header: {e}")))?;
    if width == 0 || height == 0 {
        return Err(ModelError::Image(format!(
            "the header declares an empty {width}x{height} image"
        )));
    }
    if width > limits.max_width || height > limits.max_height {
        return Err(ModelError::ImageTooLarge {
            width,
            height,
            max_width: limits.max_width,
            max_height: limits.max_height,
        });
    }
    let mut decoder = reader()?;
    let mut image_limits = image::Limits::default();
    image_limits.max_image_width = Some(limits.max_width);
    image_limits.max_image_height = Some(limits.max_height);
    decoder.limits(image_limits);
    let image = decoder
        .decode()
        .map_err(|e| ModelError::Image(format!("cannot decode image: {e}")))?;
    Ok(image.to_rgb8())
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Per output pixel: first input index and fixed-point weights (Pillow's `precompute_coeffs` followed
/// by `normalize_coeffs_8bpc`).
fn coefficients(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    const SUPPORT: f64 = 2.0;
    let scale = in_size as f64 / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = SUPPORT * filter_scale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // `as i64` truncates toward zero, as the C cast does.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let weights: Vec<f64> = (xmin..xmax)
                .map(|x| bicubic((x as f64 - center + 0.5) / filter_scale))
                .collect();
            let total: f64 = weights.iter().sum();
            let fixed = weights
                .iter()
                .map(|w| {
                    let w = if total != 0.0 { w / total } else { *w };
                    let scaled = w * f64::from(1u32 << PRECISION_BITS);
                    if w < 0.0 {
                        (scaled - 0.5) as i32
                    } else {
                        (scaled + 0.5) as i32
                    }
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// One separable pass along either axis of an interleaved RGB buffer.
fn resample_axis(
    src: &[u8],
    (width, height): (usize, usize),
    out_len: usize,
    horizontal: bool,
) -> Vec<u8> {
    let in_len = if horizontal { width } else { height };
    let coeffs = coefficients(in_len, out_len);
    let (out_w, out_h) = if horizontal {
        (out_len, height)
    } else {
        (width, out_len)
    };
    let mut out = vec![0u8; out_w * out_h * 3];
    for y in 0..out_h {
        for x in 0..out_w {
            let (start, weights) = if horizontal { &coeffs[x] } else { &coeffs[y] };
            let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
            for (i, w) in weights.iter().enumerate() {
                let (sx, sy) = if horizontal {
                    (start + i, y)
                } else {
                    (x, start + i)
                };
                let p = (sy * width + sx) * 3;
                for c in 0..3 {
                    acc[c] += i32::from(src[p + c]) * w;
                }
            }
            let q = (y * out_w + x) * 3;
            for c in 0..3 {
                out[q + c] = clip8(acc[c]);
            }
        }
    }
    out
}

/// Pillow-exact bicubic resize of an RGB image.
pub fn resize_bicubic(image: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (in_w, in_h) = (image.width() as usize, image.height() as usize);
    let (out_w, out_h) = (width as usize, height as usize);
    let mut data = image.as_raw().clone();
    let mut size = (in_w, in_h);
    // Pillow runs the pass with the smaller intermediate image first: vertical first exactly when
    // in_w·out_h < out_w·in_h (ties go horizontal first). The order changes the 8-bit rounding.
    let vertical_first = in_w * out_h < out_w * in_h;
    for horizontal in [!vertical_first, vertical_first] {
        if horizontal && out_w != in_w {
            data = resample_axis(&data, size, out_w, true);
            size = (out_w, size.1);
        } else if !horizontal && out_h != in_h {
            data = resample_axis(&data, size, out_h, false);
            size = (size.0, out_h);
        }
    }
    RgbImage::from_raw(size.0 as u32, size.1 as u32, data)
        .expect("buffer length is width * height * 3 by construction")
}

/// Resize to `size`×`size` and normalise to a `[3, size, size]` f32 tensor in [−1, 1].
pub fn preprocess(image: &RgbImage, size: u32, device: &Device) -> Result<Tensor> {
    let resized = if image.width() == size && image.height() == size {
        image.clone()
    } else {
        resize_bicubic(image, size, size)
    };
    let n = (size * size) as usize;
    let mut chw = vec![0f32; 3 * n];
    for (i, pixel) in resized.pixels().enumerate() {
        for c in 0..3 {
            chw[c * n + i] = (f32::from(pixel[c]) / 255.0 - 0.5) / 0.5;
        }
    }
    Ok(Tensor::from_vec(
        chw,
        (3, size as usize, size as usize),
        device,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicubic_weights_sum_to_one_in_fixed_point() {
        for (i, o) in [(512, 384), (100, 384), (384, 384), (7, 3)] {
            for (_, w) in coefficients(i, o) {
                let sum: i32 = w.iter().sum();
                assert!(
                    (sum - (1 << PRECISION_BITS)).abs() <= w.len() as i32,
                    "{i}->{o}: {sum}"
                );
            }
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let img = RgbImage::from_pixel(50, 70, image::Rgb([10, 128, 250]));
        let out = resize_bicubic(&img, 384, 384);
        assert!(out.pixels().all(|p| p.0 == [10, 128, 250]));
    }

    #[test]
    fn oversized_header_is_refused_before_decoding() {
        let mut bytes = Vec::new();
        let img = RgbImage::from_pixel(64, 32, image::Rgb([1, 2, 3]));
        img.write_to(&mut Cursor::new(&mut bytes), image::ImageFormat::Png)
            .unwrap();
        let limits = ImageLimits {
            max_width: 63,
            max_height: 4096,
        };
        let err = decode_image(&bytes, &limits).unwrap_err();
        assert!(
            matches!(
                err,
                ModelError::ImageTooLarge {
                    width: 64,
                    height: 32,
                    ..
                }
            ),
            "{err}"
        );
        assert_eq!(
            decode_image(&bytes, &ImageLimits::default())
                .unwrap()
                .dimensions(),
            (64, 32)
        );
        assert!(decode_image(b"not an image", &ImageLimits::default()).is_err());
    }
}
