//! The flag tables of `lab/README.md`, rendered from the clap definitions of `train`, `eval`,
//! `demo`, `vla-data`, `vla-eval` and `train-vla` and checked against the file (`NAVHEADS_BLESS=1`
//! rewrites them).

use std::path::Path;

use clap::Args;
use navheads_doctables::{check_or_bless, flag_table};

use crate::cli;

#[test]
fn lab_flag_tables_match_the_code() {
    let readme = Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md");
    let bless = "cargo test -p navheads-lab --bin navheads-lab docs_tables";
    for (marker, table) in [
        (
            "train-flags",
            flag_table(&cli::train::Args::augment_args(clap::Command::new("train"))),
        ),
        (
            "eval-flags",
            flag_table(&cli::eval::Args::augment_args(clap::Command::new("eval"))),
        ),
        (
            "demo-flags",
            flag_table(&cli::demo::Args::augment_args(clap::Command::new("demo"))),
        ),
        (
            "vla-data-flags",
            flag_table(&cli::vla_data::Args::augment_args(clap::Command::new(
                "vla-data",
            ))),
        ),
        (
            "train-vla-flags",
            flag_table(&cli::train_vla::Args::augment_args(clap::Command::new(
                "train-vla",
            ))),
        ),
        (
            "vla-eval-flags",
            flag_table(&cli::vla_eval::Args::augment_args(clap::Command::new(
                "vla-eval",
            ))),
        ),
    ] {
        assert!(table.lines().count() > 5, "{marker}: {table}");
        check_or_bless(&readme, marker, &table, bless);
    }
}
