//! Measurement, not a check (ignored by default; asserts nothing about time): step latency over
//! loopback HTTP with the embedded tiny model, and the memory one cached frame holds.
//!
//! `cargo test -p navheads-server --test step_latency -- --ignored --nocapture`

mod common;

use std::time::Instant;

use common::{TestServer, test_config};
use navheads_model::DType;
use serde_json::json;

const STEPS: usize = 200;

/// NaVILA-8B: 196 projector tokens per frame, LLaMA-3-8B hidden size 4096 (`docs/conventions.md#language-model`).
const TOKENS_PER_FRAME: usize = 196;
const HIDDEN_8B: usize = 4096;

#[test]
#[ignore = "measurement: run with --ignored --nocapture"]
fn step_latency_and_frame_memory() {
    let t = TestServer::start(test_config());
    let id = t.create(json!({"instruction": "Walk down the hallway and stop at the second door."}));
    let mut wall_ms = Vec::with_capacity(STEPS);
    let mut server_ms = Vec::with_capacity(STEPS);
    for i in 0..STEPS {
        let started = Instant::now();
        let step = t.step_ok(&id, i as u8, i as f64 * 0.25, json!({}));
        wall_ms.push(started.elapsed().as_secs_f64() * 1e3);
        server_ms.push(step["timing_ms"].clone());
    }
    let stage = |name: &str| -> Vec<f64> {
        server_ms
            .iter()
            .map(|t| t[name].as_f64().unwrap())
            .collect()
    };
    println!(
        "step latency, embedded tiny model, loopback HTTP, {STEPS} steps of one episode (ms):"
    );
    println!("| stage | p50 | p99 | max |");
    println!("|---|---|---|---|");
    for (name, mut xs) in [
        ("client wall (HTTP round trip)", wall_ms.clone()),
        ("server total", stage("total")),
        ("vision (decode + encode)", stage("vision")),
        ("llm (prefill + decode)", stage("llm")),
        ("detect", stage("detect")),
        ("queue", stage("queue")),
    ] {
        xs.sort_by(f64::total_cmp);
        println!(
            "| {name} | {:.2} | {:.2} | {:.2} |",
            quantile(&xs, 0.50),
            quantile(&xs, 0.99),
            xs[xs.len() - 1]
        );
    }
    let (_, model) = t.get("/v1/model");
    let tiny = model["frame_bytes"].as_u64().unwrap();
    let bf16 = TOKENS_PER_FRAME * HIDDEN_8B * DType::BF16.size_in_bytes();
    let f32 = TOKENS_PER_FRAME * HIDDEN_8B * DType::F32.size_in_bytes();
    println!("memory per cached frame: tiny model {tiny} B (measured on its warm-up frame);");
    println!(
        "8B shapes {TOKENS_PER_FRAME} x {HIDDEN_8B}: bf16 (CUDA) {bf16} B = {:.2} MiB, f32 (CPU) {f32} B = {:.2} MiB",
        bf16 as f64 / (1 << 20) as f64,
        f32 as f64 / (1 << 20) as f64
    );
}

/// Nearest-rank quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}
