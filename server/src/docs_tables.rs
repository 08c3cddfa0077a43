//! The two tables of the docs that restate code: the error codes of `docs/http-contract.md` (from
//! `ErrorCode::ALL`, its statuses and meanings) and the `serve` flags of `server/README.md` (from the
//! clap definition of `ServeArgs`). The test renders both from the code and fails when the markdown
//! between their markers differs; `NAVHEADS_BLESS=1 cargo test -p navheads-server --bin navheads
//! docs_tables` rewrites them instead.

use std::path::{Path, PathBuf};

use clap::Args;
use navheads_server::api::ErrorCode;

use crate::serve_cmd::ServeArgs;

fn error_table() -> String {
    let mut out = String::from("| code | status | meaning |\n|---|---|---|\n");
    for &code in ErrorCode::ALL {
        out.push_str(&format!(
            "| `{}` | {} | {} |\n",
            code.as_str(),
            code.status(),
            code.meaning()
        ));
    }
    out
}

fn serve_flags_table() -> String {
    let command = ServeArgs::augment_args(clap::Command::new("serve"));
    let mut out = String::from("| flag | default | what |\n|---|---|---|\n");
    for arg in command.get_arguments() {
        let Some(long) = arg.get_long() else {
            continue;
        };
        let takes_value = arg.get_num_args().is_none_or(|n| n.takes_values());
        let mut flag = format!("`--{long}");
        if takes_value {
            let name = arg
                .get_value_names()
                .and_then(|names| names.first())
                .map_or_else(|| long.to_uppercase().replace('-', "_"), |n| n.to_string());
            flag.push_str(&format!(" {name}"));
        }
        flag.push('`');
        if let Some(env) = arg.get_env() {
            flag.push_str(&format!(" (env `{}`)", env.to_string_lossy()));
        }
        let possible: Vec<String> = arg
            .get_possible_values()
            .iter()
            .map(|v| format!("`{}`", v.get_name()))
            .collect();
        let defaults: Vec<String> = arg
            .get_default_values()
            .iter()
            .map(|v| format!("`{}`", v.to_string_lossy()))
            .collect();
        let default = if defaults.is_empty() {
            "—".to_string()
        } else {
            defaults.join(", ")
        };
        let help = arg
            .get_long_help()
            .or(arg.get_help())
            .map(|h| h.to_string())
            .unwrap_or_default();
        let mut what = help.split_whitespace().collect::<Vec<_>>().join(" ");
        if !possible.is_empty() {
            if !what.ends_with('.') {
                what.push('.');
            }
            what.push_str(&format!(" One of {}.", possible.join(", ")));
        }
        // A `|` inside a cell, even inside backticks, would end the cell in GitHub's tables.
        let cell = |text: &str| text.replace('|', "\\|");
        out.push_str(&format!(
            "| {} | {default} | {} |\n",
            cell(&flag),
            cell(&what)
        ));
    }
    out
}

/// The markdown between `<!-- name -->` and `<!-- /name -->`.
fn between<'a>(text: &'a str, name: &str) -> Option<(usize, usize, &'a str)> {
    let open = format!("<!-- {name} -->\n");
    let close = format!("<!-- /{name} -->");
    let start = text.find(&open)? + open.len();
    let end = start + text[start..].find(&close)?;
    Some((start, end, &text[start..end]))
}

fn check_or_bless(file: &Path, marker: &str, generated: &str) {
    let text =
        std::fs::read_to_string(file).unwrap_or_else(|e| panic!("reading {}: {e}", file.display()));
    let Some((start, end, current)) = between(&text, marker) else {
        panic!(
            "{} has no `<!-- {marker} -->` … `<!-- /{marker} -->` block",
            file.display()
        );
    };
    if current == generated {
        return;
    }
    if std::env::var_os("NAVHEADS_BLESS").is_some_and(|v| v == "1") {
        let updated = format!("{}{generated}{}", &text[..start], &text[end..]);
        std::fs::write(file, updated).unwrap_or_else(|e| panic!("writing {}: {e}", file.display()));
        return;
    }
    panic!(
        "the `{marker}` table of {} is out of date with the code; regenerate it with \
         `NAVHEADS_BLESS=1 cargo test -p navheads-server --bin navheads docs_tables`.\n\
         --- in the file:\n{current}--- from the code:\n{generated}",
        file.display()
    );
}

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

#[test]
fn docs_tables_match_the_code() {
    check_or_bless(
        &repo("docs/http-contract.md"),
        "error-table",
        &error_table(),
    );
    check_or_bless(
        &repo("server/README.md"),
        "serve-flags",
        &serve_flags_table(),
    );
}

#[test]
fn the_tables_list_every_code_and_every_flag() {
    let errors = error_table();
    assert_eq!(errors.lines().count(), 2 + ErrorCode::ALL.len());
    assert!(errors.contains("| `queue_full` | 429 | "), "{errors}");
    let flags = serve_flags_table();
    for needle in [
        "| `--queue QUEUE` | `8` | ",
        "`--api-key API_KEY` (env `NAVHEADS_API_KEY`)",
        "| `--body-limit-mib BODY_LIMIT_MIB` | `8` | ",
    ] {
        assert!(flags.contains(needle), "{needle} missing from\n{flags}");
    }
}
