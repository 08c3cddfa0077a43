#!/usr/bin/env bash
# The training run of lab/models/vla-nav, end to end: single-landmark worlds, the expert's
# episodes with DART noise, a model with one token per frame (`--size tiny-p32`).
#
#   scripts/train-vla-nav.sh OUT_DIR
#
# Seeds: the data's world seeds are the splits' (train episodes 0..3999, validation 0..99), the
# run's seed is 0. Everything runs on one thread (RAYON_NUM_THREADS=1: the run is bit for bit
# reproducible at a fixed thread count, and the figures of lab/models/vla-nav/README.md were
# measured so). Release binaries are
# built first. On the 2-core development VM the whole script takes about 55 minutes.
set -euo pipefail

out=${1:?usage: scripts/train-vla-nav.sh OUT_DIR}
root=$(cd "$(dirname "$0")/.." && pwd)
cargo build --release --locked -p navheads-lab --manifest-path "$root/Cargo.toml" >&2
lab="$root/target/release/navheads-lab"
mkdir -p "$out"
cd "$out"
export RAYON_NUM_THREADS=1
worlds=(--route-landmarks 1 --world-landmarks 1-1)

"$lab" vla-data --split train --episodes 4000 --noise 0.2 "${worlds[@]}" --out train.jsonl
"$lab" vla-data --split val --episodes 100 "${worlds[@]}" --out val.jsonl

# The expert's episodes only: 12,000 steps of 8 samples (1.3 passes over the 74,005 samples).
"$lab" train-vla --data train.jsonl --val val.jsonl --out run --size tiny-p32 --steps 12000 \
    --batch 8 --lr 2e-3 --warmup 100 --seed 0 --tokenizer prompt --position-init normal \
    --val-every 250 --checkpoint-every 250
