//! The two tables of the docs that restate code: the error codes of `docs/http-contract.md` (from
//! `ErrorCode::ALL`, its statuses and meanings) and the `serve` flags of `server/README.md` (from the
//! clap definition of `ServeArgs`). The test renders both from the code and fails when the markdown
//! between their markers differs; `NAVHEADS_BLESS=1 cargo test -p navheads-server --bin navheads
//! docs_tables` rewrites them instead.

use std::path::{Path, PathBuf};

use clap::Args;
use navheads_doctables::{check_or_bless, flag_table};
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
    flag_table(&ServeArgs::augment_args(clap::Command::new("serve")))
}

const BLESS: &str = "cargo test -p navheads-server --bin navheads docs_tables";

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

#[test]
fn docs_tables_match_the_code() {
    check_or_bless(
        &repo("docs/http-contract.md"),
        "error-table",
        &error_table(),
        BLESS,
    );
    check_or_bless(
        &repo("server/README.md"),
        "serve-flags",
        &serve_flags_table(),
        BLESS,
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
