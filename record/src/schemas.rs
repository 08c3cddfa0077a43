//! The JSON Schemas of the channels (schema encoding `jsonschema`, messages as JSON). Foxglove's
//! well-known types carry their published names and fields, so Foxglove's panels (3D, Image, Plot,
//! Raw Messages) show them as they are; the navheads types are this crate's own.

use navheads_api::ActionKind;

/// `{sec, nsec}`: what Foxglove's JSON encoding calls a time.
const TIME: &str = r#"{"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}"#;

fn with_time(body: &str) -> String {
    body.replace("TIME", TIME)
}

const POSE: &str = r#"{"type": "object", "title": "foxglove.Pose", "properties": {
    "position": {"type": "object", "title": "foxglove.Vector3", "description": "metres", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}},
    "orientation": {"type": "object", "title": "foxglove.Quaternion", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}}}}"#;

/// `foxglove.PoseInFrame`.
pub fn pose_in_frame() -> String {
    with_time(&format!(
        r#"{{"title": "foxglove.PoseInFrame", "description": "A timestamped pose in a reference frame", "type": "object", "properties": {{
    "timestamp": TIME, "frame_id": {{"type": "string"}}, "pose": {POSE}}}}}"#
    ))
}

/// `foxglove.CompressedImage`.
pub fn compressed_image() -> String {
    with_time(
        r#"{"title": "foxglove.CompressedImage", "description": "A compressed image", "type": "object", "properties": {
    "timestamp": TIME, "frame_id": {"type": "string"},
    "data": {"type": "string", "contentEncoding": "base64", "description": "the image file's bytes"},
    "format": {"type": "string", "description": "`png` or `jpeg`"}}}"#,
    )
}

/// `foxglove.Grid`.
pub fn grid() -> String {
    with_time(&format!(
        r#"{{"title": "foxglove.Grid", "description": "A 2D grid of data", "type": "object", "properties": {{
    "timestamp": TIME, "frame_id": {{"type": "string"}},
    "pose": {POSE},
    "column_count": {{"type": "integer", "minimum": 0}},
    "cell_size": {{"type": "object", "title": "foxglove.Vector2", "description": "metres", "properties": {{"x": {{"type": "number"}}, "y": {{"type": "number"}}}}}},
    "row_stride": {{"type": "integer", "minimum": 0}}, "cell_stride": {{"type": "integer", "minimum": 0}},
    "fields": {{"type": "array", "items": {{"type": "object", "title": "foxglove.PackedElementField", "properties": {{
        "name": {{"type": "string"}}, "offset": {{"type": "integer", "minimum": 0}},
        "type": {{"type": "integer", "title": "foxglove.NumericType", "description": "1 UINT8, 2 INT8, 3 UINT16, 4 INT16, 5 UINT32, 6 INT32, 7 FLOAT32, 8 FLOAT64"}}}}}}}},
    "data": {{"type": "string", "contentEncoding": "base64"}}}}}}"#
    ))
}

/// `navheads.Action`: the action the VLA gave at a step; `kind` lists every [`ActionKind`] in its
/// wire spelling (`as_str`, which navheads-api's tests hold equal to serde's).
pub fn action() -> String {
    let kinds = ActionKind::ALL
        .map(|k| format!("\"{}\"", k.as_str()))
        .join(", ");
    with_time(&format!(
        r#"{{"title": "navheads.Action", "description": "The action the VLA answered (docs/http-contract.md#posting-a-step)", "type": "object", "properties": {{
    "timestamp": TIME, "step": {{"type": "integer", "minimum": 0}},
    "kind": {{"type": "string", "enum": [{kinds}]}},
    "distance_m": {{"type": ["number", "null"], "description": "metres, for forward"}},
    "angle_deg": {{"type": ["number", "null"], "description": "degrees, for turns"}},
    "raw_text": {{"type": "string"}}, "fallback": {{"type": "boolean"}}}}}}"#
    ))
}

/// `navheads.Detector`: R_t, E_t and the suspicious run at a step (plottable numbers).
pub fn detector() -> String {
    with_time(
        r#"{"title": "navheads.Detector", "description": "The navigation-heads detector at a step (docs/method.md#the-detector)", "type": "object", "properties": {
    "timestamp": TIME, "step": {"type": "integer", "minimum": 0},
    "r_t": {"type": ["number", "null"], "description": "R_t, ratio; null during the warm-up"},
    "e_t": {"type": "number", "description": "E_t, mean normalised entropy in [0, 1]"},
    "threshold": {"type": ["number", "null"], "description": "τ"},
    "consecutive": {"type": "integer", "minimum": 0},
    "anomaly": {"type": "boolean", "description": "state = anomaly"},
    "fired": {"type": "boolean"}}}"#,
    )
}

/// `navheads.Anomaly`: the step the alarm fired at, and the checkpoint to roll back to.
pub fn anomaly() -> String {
    with_time(&format!(
        r#"{{"title": "navheads.Anomaly", "description": "The detector fired", "type": "object", "properties": {{
    "timestamp": TIME, "step": {{"type": "integer", "minimum": 0}},
    "r_t": {{"type": ["number", "null"]}}, "consecutive": {{"type": "integer", "minimum": 0}},
    "checkpoint": {CHECKPOINT}}}}}"#
    ))
}

/// `navheads.Rollback`: the episode returned to its safe checkpoint.
pub fn rollback() -> String {
    with_time(
        r#"{"title": "navheads.Rollback", "description": "The server restored the safe checkpoint", "type": "object", "properties": {
    "timestamp": TIME, "to_step": {"type": "integer", "minimum": 0, "description": "the checkpoint step; later steps were undone"},
    "pose": {"type": "object", "description": "the checkpoint pose, metres and radians", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "yaw": {"type": "number"}}},
    "frames": {"type": ["integer", "null"], "description": "history length restored, when known"}}}"#,
    )
}

const CHECKPOINT: &str = r#"{"type": ["object", "null"], "properties": {"step": {"type": "integer"}, "frames": {"type": "integer"},
    "pose": {"type": "object", "description": "metres and radians", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "yaw": {"type": "number"}}}}}"#;

#[cfg(test)]
mod tests {
    #[test]
    fn every_schema_is_json_with_its_title() {
        for (name, schema) in [
            ("foxglove.PoseInFrame", super::pose_in_frame()),
            ("foxglove.CompressedImage", super::compressed_image()),
            ("foxglove.Grid", super::grid()),
            ("navheads.Action", super::action()),
            ("navheads.Detector", super::detector()),
            ("navheads.Anomaly", super::anomaly()),
            ("navheads.Rollback", super::rollback()),
        ] {
            let v: serde_json::Value =
                serde_json::from_str(&schema).unwrap_or_else(|e| panic!("{name}: {e}\n{schema}"));
            assert_eq!(v["title"], name);
            assert_eq!(v["properties"]["timestamp"]["title"], "time", "{name}");
        }
    }
}
