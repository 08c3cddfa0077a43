//! Tables in the docs that restate code (command-line flags, error codes, config parameters and
//! their defaults) are rendered from the code and kept between `<!-- name -->` and `<!-- /name -->` markers; a test of the crate that
//! owns the code calls [`check_or_bless`], which fails when the markdown differs and rewrites it
//! when `NAVHEADS_BLESS=1` is set. Used as a dev-dependency only.

use std::path::Path;

/// The flags of `command` as a markdown table: flag (with its value name and env variable),
/// default, and the help text with the allowed values.
pub fn flag_table(command: &clap::Command) -> String {
    // Building settles each argument's value count and defaults (a switch takes no value).
    let mut command = command.clone();
    command.build();
    let mut out = String::from("| flag | default | what |\n|---|---|---|\n");
    for arg in command.get_arguments() {
        let Some(long) = arg.get_long() else {
            continue;
        };
        // clap's own `--help` and `--version` say nothing about the command.
        if arg.is_hide_set() || matches!(arg.get_id().as_str(), "help" | "version") {
            continue;
        }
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

/// A markdown table of `columns` and `rows` (one cell per column); a `|` inside a cell is escaped.
pub fn table(columns: &[&str], rows: &[Vec<String>]) -> String {
    let cell = |text: &str| match text {
        "" => " ".to_string(),
        _ => format!(" {} ", text.replace('|', "\\|")),
    };
    let line = |cells: Vec<String>| format!("|{}|\n", cells.join("|"));
    let mut out = line(columns.iter().map(|c| cell(c)).collect());
    out.push_str(&format!("|{}\n", "---|".repeat(columns.len())));
    for row in rows {
        out.push_str(&line(row.iter().map(|c| cell(c)).collect()));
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

/// Panics unless the `marker` block of `file` is `generated`; with `NAVHEADS_BLESS=1` it writes
/// `generated` there instead. `regenerate` is the command that blesses, for the message.
pub fn check_or_bless(file: &Path, marker: &str, generated: &str, regenerate: &str) {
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
         `NAVHEADS_BLESS=1 {regenerate}`.\n--- in the file:\n{current}--- from the code:\n{generated}",
        file.display()
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{Arg, ArgAction};

    #[test]
    fn flags_render_with_value_names_env_defaults_and_choices() {
        let cmd = clap::Command::new("x")
            .arg(
                Arg::new("queue")
                    .long("queue")
                    .default_value("8")
                    .help("Queue | size."),
            )
            .arg(Arg::new("key").long("api-key").env("X_KEY").help("The key"))
            .arg(
                Arg::new("mode")
                    .long("mode")
                    .value_parser(["a", "b"])
                    .help("Mode"),
            )
            .arg(Arg::new("json").long("json").action(ArgAction::SetTrue));
        let t = flag_table(&cmd);
        assert!(
            t.contains("| `--queue QUEUE` | `8` | Queue \\| size. |"),
            "{t}"
        );
        assert!(
            t.contains("`--api-key API_KEY` (env `X_KEY`) | — | The key |"),
            "{t}"
        );
        assert!(t.contains("Mode. One of `a`, `b`."), "{t}");
        assert!(t.contains("| `--json` | `false` |"), "{t}");
    }

    #[test]
    fn tables_have_a_header_a_rule_and_escaped_cells() {
        let t = table(
            &["a", "b"],
            &[
                vec!["1".into(), "x | y".into()],
                vec!["2".into(), String::new()],
            ],
        );
        assert_eq!(t, "| a | b |\n|---|---|\n| 1 | x \\| y |\n| 2 | |\n");
    }

    #[test]
    fn a_stale_block_is_refused_and_a_missing_one_named() {
        let dir = std::env::temp_dir().join(format!("doctables-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("README.md");
        std::fs::write(&file, "a\n<!-- t -->\nold\n<!-- /t -->\nb\n").unwrap();
        check_or_bless(&file, "t", "old\n", "cmd");
        let stale = std::panic::catch_unwind(|| check_or_bless(&file, "t", "new\n", "cmd"));
        assert!(stale.is_err());
        let missing = std::panic::catch_unwind(|| check_or_bless(&file, "u", "x\n", "cmd"));
        assert!(missing.is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
