//! Request validation, before anything reaches the inference worker (TGI's `validation.rs` layer):
//! images (base64, header, size, decode), poses, instructions and detector configs. Each refusal
//! is a [`ValidationError`]; `crate::http::error` gives it its status.

use base64::Engine;
use image::RgbImage;
use navheads_model::{ImageLimits, ModelError};

use crate::api::{DetectorConfig, FieldError, HeadId};

/// A request the contract refuses, naming the field at fault.
#[derive(Debug, thiserror::Error)]
pub enum ValidationError {
    #[error("`image` is not valid base64")]
    Base64(#[source] base64::DecodeError),
    /// Not a PNG or JPEG, over the size limit, or not decodable.
    #[error("`image`")]
    Image(#[source] ModelError),
    #[error("`{}`: {}", .0.field, .0.message)]
    Field(FieldError),
    #[error(transparent)]
    Detector(#[from] DetectorError),
}

/// A detector config that does not fit the model or breaks the contract's bounds.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DetectorError {
    #[error(
        "`detector.heads[{index}]`: [{}, {}] is not a head of this model ({layers} layers x {heads} heads)",
        .head.0, .head.1
    )]
    NoSuchHead {
        index: usize,
        head: HeadId,
        layers: usize,
        heads: usize,
    },
    #[error("`detector.heads`: {listed} heads listed, the model has {total}")]
    TooManyHeads { listed: usize, total: usize },
    #[error("`detector.{}`: {}", .0.field, .0.message)]
    Field(FieldError),
}

/// Decodes a step's `image`: base64 (an optional `data:image/…;base64,` prefix), then the header
/// (format and dimensions, read before any pixel is decoded, so a decompression bomb costs nothing),
/// then the full decode to RGB.
pub fn decode_step_image(image: &str, limits: &ImageLimits) -> Result<RgbImage, ValidationError> {
    let payload = strip_data_url(image.trim());
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(payload)
        .map_err(ValidationError::Base64)?;
    navheads_model::decode_image(&bytes, limits).map_err(ValidationError::Image)
}

fn strip_data_url(image: &str) -> &str {
    match image.strip_prefix("data:") {
        Some(rest) => rest.split_once(";base64,").map_or(rest, |(_, data)| data),
        None => image,
    }
}

/// A field-level check of the contract types (`navheads_api`'s `validate` methods), naming the
/// field.
pub fn field(result: Result<(), FieldError>) -> Result<(), ValidationError> {
    result.map_err(ValidationError::Field)
}

/// Every head inside the model, then the contract's own detector checks (at least one head, none
/// twice, W and P in 1 ..= 1,000, τ finite and ≥ 0), naming the field. The model's bounds run
/// first: they cap the number of heads, which bounds the quadratic duplicate check.
pub fn check_detector(
    cfg: &DetectorConfig,
    layers: usize,
    heads: usize,
) -> Result<(), DetectorError> {
    if let Some((index, &head)) = cfg
        .heads
        .iter()
        .enumerate()
        .find(|(_, (l, h))| *l >= layers || *h >= heads)
    {
        return Err(DetectorError::NoSuchHead {
            index,
            head,
            layers,
            heads,
        });
    }
    if cfg.heads.len() > layers * heads {
        return Err(DetectorError::TooManyHeads {
            listed: cfg.heads.len(),
            total: layers * heads,
        });
    }
    cfg.validate().map_err(DetectorError::Field)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use image::ImageEncoder;
    use image::codecs::png::PngEncoder;

    /// A PNG of the given size, base64-encoded.
    pub(crate) fn png_b64(width: u32, height: u32) -> String {
        let img = RgbImage::from_fn(width, height, |x, y| image::Rgb([x as u8, y as u8, 128]));
        let mut bytes = Vec::new();
        PngEncoder::new(&mut bytes)
            .write_image(img.as_raw(), width, height, image::ExtendedColorType::Rgb8)
            .unwrap();
        base64::engine::general_purpose::STANDARD.encode(bytes)
    }

    /// A PNG that declares `width` × `height` in its IHDR but carries a few bytes of pixel data:
    /// what a decompression bomb looks like to the header check.
    pub(crate) fn png_header_only(width: u32, height: u32) -> Vec<u8> {
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&width.to_be_bytes());
        ihdr.extend_from_slice(&height.to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        for (kind, data) in [
            (&b"IHDR"[..], &ihdr[..]),
            (b"IDAT", &[0x78, 0x9c, 0x03, 0x00][..]),
            (b"IEND", &[][..]),
        ] {
            let mut chunk = kind.to_vec();
            chunk.extend_from_slice(data);
            out.extend_from_slice(&(data.len() as u32).to_be_bytes());
            out.extend_from_slice(&chunk);
            out.extend_from_slice(&crc32(&chunk).to_be_bytes());
        }
        out
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut crc = 0xffff_ffffu32;
        for &b in data {
            crc ^= u32::from(b);
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xedb8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }

    #[test]
    fn decodes_png_with_or_without_data_url() {
        let limits = ImageLimits::default();
        let b64 = png_b64(5, 3);
        let img = decode_step_image(&b64, &limits).unwrap();
        assert_eq!(img.dimensions(), (5, 3));
        let img = decode_step_image(&format!("data:image/png;base64,{b64}"), &limits).unwrap();
        assert_eq!(img.get_pixel(4, 2).0, [4, 2, 128]);
    }

    #[test]
    fn bad_images_get_their_codes() {
        use crate::api::ErrorCode;
        use crate::http::error::ApiError;
        let limits = ImageLimits::default();
        let b64 = |bytes: &[u8]| base64::engine::general_purpose::STANDARD.encode(bytes);
        let cases = [
            ("%%% not base64".to_string(), ErrorCode::BadBase64),
            (b64(b"plain text, not an image"), ErrorCode::InvalidImage),
            (
                b64(&png_header_only(100_000, 100_000)),
                ErrorCode::ImageTooLarge,
            ),
            (b64(&png_header_only(4097, 16)), ErrorCode::ImageTooLarge),
            // A valid header over a missing body: passes the header check, fails the decode.
            (b64(&png_header_only(64, 64)), ErrorCode::InvalidImage),
            (
                b64(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;"),
                ErrorCode::InvalidImage,
            ),
        ];
        for (image, code) in cases {
            let err = ApiError::from(decode_step_image(&image, &limits).unwrap_err());
            assert_eq!(err.code, code, "{}", err.message);
        }
    }

    #[test]
    fn field_errors_become_invalid_field_naming_the_field() {
        use crate::api::ErrorCode;
        use crate::http::error::ApiError;
        let err = ApiError::from(
            field(Err(FieldError::new(
                "pose.y",
                "must be a finite number, got NaN",
            )))
            .unwrap_err(),
        );
        assert_eq!(err.code, ErrorCode::InvalidField);
        assert_eq!(err.message, "`pose.y`: must be a finite number, got NaN");
        assert!(field(Ok(())).is_ok());
    }

    #[test]
    fn detector_configs_are_checked_against_the_model() {
        let cfg: DetectorConfig = serde_json::from_str(
            r#"{"heads": [[1, 3]], "window": 4, "patience": 2, "threshold": 1.0}"#,
        )
        .unwrap();
        assert!(check_detector(&cfg, 2, 4).is_ok());
        let err = crate::http::error::ApiError::from(check_detector(&cfg, 2, 3).unwrap_err());
        assert_eq!(err.code, crate::api::ErrorCode::InvalidDetector);
        assert!(
            err.message.contains("`detector.heads[0]`: [1, 3]"),
            "{}",
            err.message
        );
        let err = check_detector(
            &DetectorConfig {
                window: 0,
                ..cfg.clone()
            },
            2,
            4,
        )
        .unwrap_err();
        assert!(err.to_string().contains("detector.window"), "{err}");
        let huge = DetectorConfig {
            window: usize::MAX,
            ..cfg.clone()
        };
        assert!(
            check_detector(&huge, 2, 4)
                .unwrap_err()
                .to_string()
                .contains("1 to 1000")
        );
        let many = DetectorConfig {
            heads: vec![(0, 0); 9],
            ..cfg.clone()
        };
        assert!(
            check_detector(&many, 2, 4)
                .unwrap_err()
                .to_string()
                .contains("9 heads listed")
        );
    }
}
