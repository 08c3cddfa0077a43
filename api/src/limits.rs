//! The bounds a request body must keep, in one place: the server's validators enforce them through
//! the `validate` methods of the request types, and the OpenAPI document states them, because its
//! schemas are built from these same constants (`crate::schema`, feature `openapi`).

use crate::FieldError;

/// Longest `instruction`, in characters (Unicode scalar values, which is what JSON Schema's
/// `maxLength` counts). NaVILA's 4,096-token context holds 8 × 196 image tokens and ≈ 150 prompt
/// tokens; R2R's longest instructions are under 1,000 characters.
pub const MAX_INSTRUCTION_CHARS: usize = 4000;

/// Longest `source_episode_id`, characters (R2R ids are a few digits).
pub const MAX_SOURCE_ID_CHARS: usize = 256;

/// Largest W and P of a detector, VLA steps: twice VLN-CE's 500-step episode limit (the paper sweeps
/// 1..10). A bound keeps a hostile config from sizing the detector's buffer.
pub const MAX_WINDOW_OR_PATIENCE: usize = 1000;

/// The regular expression a non-blank text matches: one character outside Unicode's White_Space
/// set, which is exactly the set `char::is_whitespace` (and so `str::trim`) uses. The set is
/// spelled out instead of `\S` because `\s` differs between regex dialects (ECMA-262 counts
/// U+FEFF, Python's `re` counts U+001C..U+001F, neither matches Unicode); spelled out, the
/// document's `pattern` and [`check_text`] agree on every string in every dialect.
pub const NOT_BLANK_PATTERN: &str =
    "[^\\t-\\r \\u0085\\u00a0\\u1680\\u2000-\\u200a\\u2028\\u2029\\u202f\\u205f\\u3000]";

/// SPL's range, inclusive.
pub const SPL_MIN: f64 = 0.0;
/// SPL's range, inclusive.
pub const SPL_MAX: f64 = 1.0;

/// A text field: not blank (see [`NOT_BLANK_PATTERN`]) and at most `max_chars` characters.
pub fn check_text(field: &'static str, value: &str, max_chars: usize) -> Result<(), FieldError> {
    if value.trim().is_empty() {
        return Err(FieldError::new(field, "must not be blank"));
    }
    let chars = value.chars().count();
    if chars > max_chars {
        return Err(FieldError::new(
            field,
            format!("is {chars} characters, the limit is {max_chars}"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_blank_pattern_is_exactly_unicode_white_space() {
        // Every scalar value: the pattern (compiled by a third dialect, Rust's regex) matches a
        // one-character string exactly when `char::is_whitespace` says it is not white space.
        let pattern = regex::Regex::new(NOT_BLANK_PATTERN).unwrap();
        let mut buf = [0u8; 4];
        for c in (0..=0x10ffff).filter_map(char::from_u32) {
            assert_eq!(
                pattern.is_match(c.encode_utf8(&mut buf)),
                !c.is_whitespace(),
                "U+{:04X}",
                c as u32
            );
        }
    }

    #[test]
    fn text_checks_count_characters_and_name_the_field() {
        assert!(check_text("instruction", "go", 2).is_ok());
        // Two characters, six bytes: the limit counts characters, as the schema's maxLength does.
        assert!(check_text("instruction", "前進", 2).is_ok());
        let err = check_text("instruction", "abc", 2).unwrap_err();
        assert_eq!(err.field, "instruction");
        assert!(err.message.contains("limit is 2"), "{}", err.message);
        for blank in ["", " ", "\t\n", "\u{3000}\u{a0}"] {
            assert!(
                check_text("source_episode_id", blank, 10).is_err(),
                "{blank:?}"
            );
        }
        // U+001C is white space to Python's `\s` but not to Unicode: not blank, on both sides.
        assert!(check_text("instruction", "\u{1c}", 10).is_ok());
    }
}
