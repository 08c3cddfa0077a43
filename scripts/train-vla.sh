#!/usr/bin/env bash
# The training run of lab/models/vla-tiny, end to end: the simulator's episodes, the first leg
# of training, two DAgger rounds with the model so far, and the rest of training on all of it.
#
#   scripts/train-vla.sh OUT_DIR
#
# Seeds: the data's world seeds are the splits' (train episodes 0..3999 and, for DAgger,
# 10000..10599 and 20000..20599; validation 0..99), the run's seed is 0. Training uses RAYON_NUM_THREADS=2 (the
# run is bit for bit reproducible at a fixed thread count), DAgger collection one thread.
# Release binaries are built first. On the 2-core development VM the whole script takes about
# 75 minutes of training plus 10 of data.
set -euo pipefail

out=${1:?usage: scripts/train-vla.sh OUT_DIR}
root=$(cd "$(dirname "$0")/.." && pwd)
cargo build --release --locked -p navheads-lab --manifest-path "$root/Cargo.toml" >&2
lab="$root/target/release/navheads-lab"
mkdir -p "$out"
cd "$out"
export RAYON_NUM_THREADS=2

"$lab" vla-data --split train --episodes 4000 --noise 0.2 --out train.jsonl
"$lab" vla-data --split val --episodes 100 --out val.jsonl

train() {
    "$lab" train-vla --val val.jsonl --out run "$@"
}
# The first leg: the expert's episodes with DART noise, schedule of 1,800 steps, paused at 600.
# The checkpoint was trained with the byte-level tokenizer, before `--tokenizer prompt` became the
# default.
train --data train.jsonl --size tiny --steps 1800 --batch 8 --lr 2e-3 --warmup 100 --seed 0 \
    --tokenizer bytes --position-init normal --val-every 100 --checkpoint-every 100 --stop-at 600
# DAgger: the step-600 model drives half the steps, the expert labels every step.
RAYON_NUM_THREADS=1 "$lab" vla-data --split train --first 10000 --episodes 600 \
    --learner run/model --beta 0.5 --out dagger1.jsonl
train --data train.jsonl --resume --stop-at 700
# On the expert's episodes and the DAgger episodes twice (27 % of the samples), the schedule
# shortened to 1,600 steps; paused at 1,000 for a second round.
cat train.jsonl dagger1.jsonl dagger1.jsonl > mix1.jsonl
train --data mix1.jsonl --resume --steps 1600 --stop-at 1000
# DAgger, second round: the step-1,000 model drives 70 % of the steps.
RAYON_NUM_THREADS=1 "$lab" vla-data --split train --first 20000 --episodes 600 \
    --learner run/model --beta 0.3 --out dagger2.jsonl
train --data mix1.jsonl --resume --stop-at 1100
# The rest: the first 2,000 expert episodes and both DAgger rounds twice (65 % of the samples).
head -n 2000 train.jsonl > train2000.jsonl
cat train2000.jsonl dagger1.jsonl dagger1.jsonl dagger2.jsonl dagger2.jsonl > mix2.jsonl
train --data mix2.jsonl --resume
