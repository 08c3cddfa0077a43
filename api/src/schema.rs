//! OpenAPI schemas of the constrained request fields, built from the constants of [`crate::limits`]
//! that the validators enforce, so the document and the checks cannot drift (feature `openapi`).
//! The fields use them through `#[schema(schema_with = …)]`.
//!
//! Bounds that depend on the served model (which layers and heads exist) cannot be known here;
//! the server adds them to the document once the model is loaded.

use utoipa::openapi::schema::{
    ArrayBuilder, ArrayItems, KnownFormat, ObjectBuilder, Schema, SchemaFormat, SchemaType, Type,
};
use utoipa::openapi::{Array, Object, RefOr};

use crate::limits::{
    MAX_INSTRUCTION_CHARS, MAX_SOURCE_ID_CHARS, MAX_WINDOW_OR_PATIENCE, NOT_BLANK_PATTERN, SPL_MAX,
    SPL_MIN,
};

fn text(max_chars: usize, nullable: bool, description: &str) -> Object {
    let kind = if nullable {
        SchemaType::from_iter([Type::String, Type::Null])
    } else {
        SchemaType::Type(Type::String)
    };
    ObjectBuilder::new()
        .schema_type(kind)
        .min_length(Some(1))
        .max_length(Some(max_chars))
        .pattern(Some(NOT_BLANK_PATTERN))
        .description(Some(description))
        .build()
}

/// `instruction`: not blank, at most [`MAX_INSTRUCTION_CHARS`] characters.
pub fn instruction() -> Object {
    text(
        MAX_INSTRUCTION_CHARS,
        false,
        "The navigation instruction, verbatim: not blank, at most 4,000 characters.",
    )
}

/// `source_episode_id`: optional, not blank, at most [`MAX_SOURCE_ID_CHARS`] characters.
pub fn source_episode_id() -> Object {
    text(
        MAX_SOURCE_ID_CHARS,
        true,
        "The dataset episode this run follows (an R2R `episode_id`), written to the log header so \
         `navheads study label` finds its reference path; not blank, at most 256 characters. The \
         server's id is used when absent.",
    )
}

/// One `[layer, head]` pair of non-negative integers.
pub fn head_pair() -> Array {
    let index = |what: &str| {
        Schema::Object(
            ObjectBuilder::new()
                .schema_type(Type::Integer)
                .minimum(Some(0))
                .description(Some(what))
                .build(),
        )
    };
    ArrayBuilder::new()
        .prefix_items([index("layer, 0-based"), index("head, 0-based")])
        .items(ArrayItems::False)
        .min_items(Some(2))
        .max_items(Some(2))
        .build()
}

/// `detector.heads`: at least one pair, no pair twice.
pub fn heads() -> Array {
    ArrayBuilder::new()
        .items(RefOr::T(Schema::Array(head_pair())))
        .min_items(Some(1))
        .unique_items(true)
        .description(Some(
            "H_nav: the heads whose entropy is averaged into E_t, as `[layer, head]` pairs (0-based), \
             at least one, none twice, each inside the model (the served model's bounds are filled \
             in once it is loaded).",
        ))
        .build()
}

fn steps(description: &str) -> Object {
    ObjectBuilder::new()
        .schema_type(Type::Integer)
        .minimum(Some(1))
        .maximum(Some(MAX_WINDOW_OR_PATIENCE as u64))
        .description(Some(description))
        .build()
}

/// `detector.window`: 1 ..= [`MAX_WINDOW_OR_PATIENCE`].
pub fn window() -> Object {
    steps("W: number of past E values in the rolling mean of Eq. 5, VLA steps, 1 to 1,000.")
}

/// `detector.patience`: 1 ..= [`MAX_WINDOW_OR_PATIENCE`].
pub fn patience() -> Object {
    steps("P: consecutive suspicious steps before the alarm fires, VLA steps, 1 to 1,000.")
}

/// `detector.threshold`: a ratio ≥ 0.
pub fn threshold() -> Object {
    ObjectBuilder::new()
        .schema_type(Type::Number)
        .minimum(Some(0.0))
        .description(Some(
            "τ: threshold on R_t (dimensionless ratio, ≥ 0; 0 with `above` makes every scored step \
             suspicious).",
        ))
        .build()
}

/// `spl`: in [[`SPL_MIN`], [`SPL_MAX`]].
pub fn spl() -> Object {
    ObjectBuilder::new()
        .schema_type(Type::Number)
        .minimum(Some(SPL_MIN))
        .maximum(Some(SPL_MAX))
        .description(Some("Success weighted by path length, in [0, 1]."))
        .build()
}

/// `image`: base64 (`format: byte`) of a PNG or JPEG.
pub fn image() -> Object {
    ObjectBuilder::new()
        .schema_type(Type::String)
        .format(Some(SchemaFormat::KnownFormat(KnownFormat::Byte)))
        .description(Some(
            "The current RGB frame: base64 (RFC 4648, padded) of a PNG or JPEG whose sides are \
             within the server's image limit (`--max-image-side`, 4096 px by default). A \
             `data:image/…;base64,` prefix is also accepted.",
        ))
        .build()
}
