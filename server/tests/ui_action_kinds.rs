//! The dashboard (`server/ui/app.js`) names each action kind in its `ACTION_TEXT` table; its keys
//! must be `ActionKind`'s wire spellings, all of them and nothing else, or a new kind would show
//! as its raw spelling and a renamed one never match.

use std::collections::BTreeSet;

use navheads_api::ActionKind;

/// The keys of `const ACTION_TEXT = { key: …, … };` in `app.js`, one entry a line.
fn action_text_keys(js: &str) -> Vec<String> {
    let start = js
        .find("const ACTION_TEXT = {")
        .expect("app.js defines ACTION_TEXT");
    let body = &js[start..];
    let end = body.find("\n};").expect("ACTION_TEXT's closing `};`");
    body[..end]
        .lines()
        .skip(1)
        .filter_map(|line| {
            line.trim()
                .split_once(':')
                .map(|(k, _)| k.trim().to_string())
        })
        .collect()
}

#[test]
fn the_dashboard_names_every_action_kind_as_the_wire_spells_it() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/ui/app.js");
    let js = std::fs::read_to_string(path).expect("server/ui/app.js");
    let keys = action_text_keys(&js);
    let unique: BTreeSet<&str> = keys.iter().map(String::as_str).collect();
    assert_eq!(
        unique.len(),
        keys.len(),
        "a key twice in ACTION_TEXT: {keys:?}"
    );
    let wire: BTreeSet<String> = ActionKind::ALL
        .iter()
        .map(|k| match serde_json::to_value(k).unwrap() {
            serde_json::Value::String(s) => s,
            other => panic!("{k:?} serializes as {other}"),
        })
        .collect();
    assert_eq!(
        unique,
        wire.iter().map(String::as_str).collect::<BTreeSet<_>>(),
        "ACTION_TEXT in {path} against ActionKind's serde names"
    );
}

#[test]
fn the_table_reader_sees_every_entry() {
    let js =
        "x\nconst ACTION_TEXT = {\n  forward: (a) => `f`,\n  stop: () => \"stop\",\n};\ny: 1\n";
    assert_eq!(action_text_keys(js), ["forward", "stop"]);
}
