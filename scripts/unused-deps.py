#!/usr/bin/env python3
"""Fails when a workspace member declares a dependency its code never names.

For each member of the root Cargo.toml's `[workspace] members`, every key of `[dependencies]`,
`[dev-dependencies]` and `[build-dependencies]` (and their `[target.*]` forms) must be named in
that member's Rust sources, spelt with `-` as `_` (the key, not `package =`, is the name the code
sees, so renamed packages work): as a path (`name::…`), a `use name`, an `extern crate name`, or a
string serde reads as a path (`#[serde(with = "name")]`). Normal and dev-dependencies are looked
for in every `.rs` file of the member (`src/`, `tests/`, `benches/`, `examples/`, `build.rs`), as
cargo-machete does; build dependencies in `build.rs` only.

A feature that forwards to a dependency (`cuda = ["candle-core/cuda"]`) does not make it used.
A dependency kept only for what it switches on in the build (a feature of a crate that another
dependency links) is listed, with the reason in a comment beside it, under
`[package.metadata.cargo-machete] ignored = [...]`, cargo-machete's key, so either tool reads it.
Comments are skipped, so a crate named only in prose counts as unused.

    python3 scripts/unused-deps.py        # from anywhere in the repository; exit 1 on a finding
"""

import pathlib
import re
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parent.parent
EVERYWHERE = ("src", "tests", "benches", "examples", "build.rs")
KINDS = {
    "dependencies": EVERYWHERE,
    "dev-dependencies": EVERYWHERE,
    "build-dependencies": ("build.rs",),
}
# A `//` comment to the end of the line, but not the `//` of a URL in a string (`https://`).
LINE_COMMENT = re.compile(r"(?<!:)//[^\n]*")
BLOCK_COMMENT = re.compile(r"/\*.*?\*/", re.S)


def declared(manifest):
    """(kind, key) for every dependency the manifest declares, target-specific ones included."""
    tables = [manifest]
    tables += [t for t in manifest.get("target", {}).values() if isinstance(t, dict)]
    for table in tables:
        for kind in KINDS:
            for key in table.get(kind, {}):
                yield kind, key


def source_text(member, places):
    texts = []
    for place in places:
        path = member / place
        files = [path] if path.is_file() else sorted(path.rglob("*.rs")) if path.is_dir() else []
        for f in files:
            text = f.read_text(encoding="utf-8")
            texts.append(LINE_COMMENT.sub("", BLOCK_COMMENT.sub("", text)))
    return "\n".join(texts)


def named(crate, text):
    c = re.escape(crate)
    pattern = (
        rf"(?<![\w:]){c}\s*::|\buse\s+{c}\b|\bextern\s+crate\s+{c}\b"
        rf'|\b(?:with|serialize_with|deserialize_with|crate)\s*=\s*"{c}(?:::[\w:]*)?"'
    )
    return re.search(pattern, text) is not None


def main():
    workspace = tomllib.loads((ROOT / "Cargo.toml").read_text(encoding="utf-8"))
    findings = []
    for name in workspace["workspace"]["members"]:
        member = ROOT / name
        manifest = tomllib.loads((member / "Cargo.toml").read_text(encoding="utf-8"))
        metadata = manifest.get("package", {}).get("metadata", {})
        ignored = set(metadata.get("cargo-machete", {}).get("ignored", []))
        texts = {}
        for kind, key in declared(manifest):
            if key in ignored:
                continue
            if kind not in texts:
                texts[kind] = source_text(member, KINDS[kind])
            if not named(key.replace("-", "_"), texts[kind]):
                where = ", ".join(p for p in KINDS[kind] if (member / p).exists())
                findings.append(f"{name}/Cargo.toml: [{kind}] {key} is named nowhere in {where}")
    for line in findings:
        print(line, file=sys.stderr)
    if findings:
        print(
            "remove them, or list one kept for its build effect under "
            "[package.metadata.cargo-machete] ignored, saying why",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
