#!/usr/bin/env bash
# The recipes tried after lab/models/vla-tiny, each against the answers' marginal
# (scripts/answer_marginal.py) and, where a checkpoint was exported, closed loop on 20 validation
# episodes. lab/README.md#what-the-model-does-not-learn reports them.
#
#   scripts/vla-trials.sh OUT_DIR
#
# Data: single-goal routes (`--route-landmarks 1`) in the default worlds (6-9 landmarks) and in
# worlds of 1-4 landmarks; train episodes 0..3999 with DART noise 0.2, validation 0..99. Runs:
#   a  6-9 worlds, a 3,000-step schedule paused at 500, 800 and 900;
#   b  a, continued from step 900 on the 1-4 worlds with the schedule stretched to 5,000 steps,
#      paused at 1,000;
#   c  1-4 worlds from scratch with `--position-init sincos`, a 5,000-step schedule paused at
#      1,300;
#   side-*  the synthetic side task (`synthetic-side:20000`): 400 steps with sine-cosine position
#      embeddings at three learning rates and with N(0, 0.02) ones at 2e-3, and a 3,000-step
#      schedule paused at 1,200.
# Seed 0 everywhere, batch 8, peak learning rate 2e-3 and 100 warmup steps unless named. The
# runs are bit for bit reproducible at a fixed RAYON_NUM_THREADS (default 2 here); the figures in
# the README came from runs whose legs ran at 2 and then 1 thread, so the last digits may differ.
set -euo pipefail

out=${1:?usage: scripts/vla-trials.sh OUT_DIR}
root=$(cd "$(dirname "$0")/.." && pwd)
cargo build --release --locked -p navheads-lab --manifest-path "$root/Cargo.toml" >&2
lab="$root/target/release/navheads-lab"
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
mkdir -p "$out"
cd "$out"
stamp() { echo "== $(date -u +%H:%M:%S) $*" >&2; }

for w in 6-9 1-4; do
    stamp "data, worlds of $w landmarks"
    "$lab" vla-data --split train --episodes 4000 --route-landmarks 1 --world-landmarks "$w" \
        --noise 0.2 --out "train-$w.jsonl" | tail -n 1
    "$lab" vla-data --split val --episodes 100 --route-landmarks 1 --world-landmarks "$w" \
        --out "val-$w.jsonl" | tail -n 1
done

# Closed loop on 20 validation episodes of worlds W with the checkpoint in RUN/model.
closed_loop() {
    "$lab" vla-eval --model "$1/model" --split val --episodes 20 --route-landmarks 1 \
        --world-landmarks "$2" --out "$1/closed-loop-$3-$2.json" | tail -n 1
}

stamp "a: 6-9 worlds, N(0, 0.02) position embeddings"
common=(--size tiny --batch 8 --lr 2e-3 --warmup 100 --seed 0 --val-every 100 --checkpoint-every 100)
"$lab" train-vla --data train-6-9.jsonl --val val-6-9.jsonl --out a "${common[@]}" \
    --steps 3000 --stop-at 500
closed_loop a 6-9 500
"$lab" train-vla --data train-6-9.jsonl --val val-6-9.jsonl --out a --resume --stop-at 800
closed_loop a 6-9 800
"$lab" train-vla --data train-6-9.jsonl --val val-6-9.jsonl --out a --resume --stop-at 900

stamp "b: a's step 900 on 1-4 worlds"
cp -r a b
"$lab" train-vla --data train-1-4.jsonl --val val-1-4.jsonl --out b --resume --steps 5000 --stop-at 1000
closed_loop b 1 1000
closed_loop b 1-4 1000

stamp "c: 1-4 worlds from scratch, sine-cosine position embeddings"
"$lab" train-vla --data train-1-4.jsonl --val val-1-4.jsonl --out c "${common[@]}" \
    --position-init sincos --steps 5000 --stop-at 1300
closed_loop c 1-4 1300

side() {
    stamp "side task: $*"
    "$lab" train-vla --data synthetic-side:20000 --size tiny --batch 8 --warmup 50 --val-every 50 \
        --checkpoint-every 400 "$@"
}
for lr in 6e-4 2e-3 6e-3; do
    side --out "side-sincos-$lr" --lr "$lr" --steps 400 --position-init sincos
done
side --out side-normal --lr 2e-3 --steps 400
side --out side-sincos-long --lr 2e-3 --steps 3000 --position-init sincos --val-every 100 \
    --checkpoint-every 100 --stop-at 1200

for w in 6-9 1-4; do
    python3 "$root/scripts/answer_marginal.py" "train-$w.jsonl" "val-$w.jsonl" c/model
done
stamp "done: $out"
