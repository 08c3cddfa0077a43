//! Training throughput of the VLA (forward + backward + AdamW) at its sizes and batch sizes, on the
//! synthetic task's 64 × 64 frames: `cargo run --release -p navheads-lab --example vla_throughput
//! -- [STEPS] [SIZE:BATCH[:full][:bytes] ...]`. Prints a Markdown table; the first step of each row
//! is a warm-up. `:full` runs the prompt's shared prefix in every sample instead of once per batch,
//! `:bytes` builds the net with the byte-level tokenizer instead of the default `prompt` one.

use std::time::Instant;

use navheads_lab::vla::{SyntheticSource, VlaSize, VlaTokenizer, VlaTrainConfig, VlaTrainer};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let steps: usize = args.next().map_or(Ok(4), |s| s.parse())?;
    let mut rows: Vec<(String, usize, bool, VlaTokenizer)> = args
        .map(|a| {
            let mut parts = a.split(':');
            let s = parts.next().unwrap_or("tiny").to_string();
            let b = parts.next().and_then(|b| b.parse().ok()).unwrap_or(8);
            let flags: Vec<&str> = parts.collect();
            let tokenizer = if flags.contains(&"bytes") {
                VlaTokenizer::Bytes
            } else {
                VlaTokenizer::Prompt
            };
            (s, b, !flags.contains(&"full"), tokenizer)
        })
        .collect();
    if rows.is_empty() {
        let p = VlaTokenizer::Prompt;
        rows = vec![
            ("tiny".into(), 1, true, p),
            ("tiny".into(), 4, false, p),
            ("tiny".into(), 4, true, p),
            ("tiny".into(), 8, true, p),
            ("base".into(), 8, true, p),
        ];
    }
    let data = SyntheticSource::new(0, 4096, 64);
    println!("| size | parameters | batch | prefix | sequence (tokens) | s/step | samples/s |");
    println!("|---|---|---|---|---|---|---|");
    for (name, batch, shared, tokenizer) in rows {
        let size = VlaSize::named(&name).ok_or_else(|| anyhow::anyhow!("size {name}"))?;
        let mut t = VlaTrainer::new(VlaTrainConfig {
            size,
            batch,
            tokenizer,
            ..VlaTrainConfig::default()
        })?;
        t.net.set_shared_prefix(shared);
        t.train_step(&data)?;
        let start = Instant::now();
        for _ in 0..steps {
            t.train_step(&data)?;
        }
        let per = start.elapsed().as_secs_f64() / steps as f64;
        let layout = t.net.tokenizer().layout(
            "Go forward to the blue wall, then turn left.",
            8,
            size.tokens_per_frame(),
        )?;
        println!(
            "| {name} | {} | {batch} | {} | {} + answer | {per:.3} | {:.2} |",
            t.net.parameter_count(),
            if shared {
                "once per batch"
            } else {
                "per sample"
            },
            layout.expanded_len,
            batch as f64 / per
        );
    }
    Ok(())
}
