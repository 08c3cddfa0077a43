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
#      schedule paused at 1,200;
#   side-p16, side-p32, side-single-p32, colour-p32  the synthetic tasks at 4 and 1 tokens per
#      frame;
#   nav, dagger, curriculum  single-landmark worlds at 1 token per frame: the run of
#      lab/models/vla-nav, the same with three DAgger rounds, and after the single-block side task.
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

# A synthetic task DATA at size SIZE, then train-vla's other flags.
synthetic() {
    stamp "synthetic task: $*"
    "$lab" train-vla --data "$1" --size "$2" --batch 8 --warmup 50 --val-every 50 \
        --checkpoint-every 400 "${@:3}"
}
for lr in 6e-4 2e-3 6e-3; do
    synthetic synthetic-side:20000 tiny --out "side-sincos-$lr" --lr "$lr" --steps 400 \
        --position-init sincos
done
synthetic synthetic-side:20000 tiny --out side-normal --lr 2e-3 --steps 400
synthetic synthetic-side:20000 tiny --out side-sincos-long --lr 2e-3 --steps 3000 \
    --position-init sincos --val-every 100 --checkpoint-every 100 --stop-at 1200

# Fewer tokens per frame (lab/README.md#one-token-per-frame): the side task at 4 and 1 tokens,
# the single-block side task and the colour task at 1, one thread each.
export RAYON_NUM_THREADS=1
synthetic synthetic-side:20000 tiny-p16 --out side-p16 --lr 2e-3 --steps 1000 --stop-at 650
synthetic synthetic-side:20000 tiny-p32 --out side-p32 --lr 2e-3 --steps 1000
synthetic synthetic-side-single:20000 tiny-p32 --out side-single-p32 --lr 2e-3 --steps 1000 \
    --stop-at 500
synthetic synthetic:4000 tiny-p32 --out colour-p32 --lr 2e-3 --steps 300 --val-every 25 \
    --stop-at 225

# Single-landmark worlds at one token per frame: the run of lab/models/vla-nav
# (scripts/train-vla-nav.sh, here with its DAgger data collected at step 2,750 and its state at
# 4,000 kept) and two variants. Closed loop on N validation episodes of RUN/model at STEP.
nav_loop() {
    "$lab" vla-eval --model "$1/model" --split val --episodes "$3" "${one[@]}" \
        --out "$1/closed-loop-$2.json" | tail -n 1
}
one=(--route-landmarks 1 --world-landmarks 1-1)
stamp "data, single-landmark worlds"
"$lab" vla-data --split train --episodes 4000 --noise 0.2 "${one[@]}" --out train-1.jsonl | tail -n 1
"$lab" vla-data --split val --episodes 100 "${one[@]}" --out val-1.jsonl | tail -n 1
nav=(--data train-1.jsonl --val val-1.jsonl)
p32=(--size tiny-p32 --batch 8 --lr 2e-3 --warmup 100 --seed 0 --tokenizer prompt
    --position-init normal --steps 12000)
"$lab" train-vla "${nav[@]}" --out nav "${p32[@]}" --val-every 250 --checkpoint-every 250 \
    --stop-at 2750
nav_loop nav 2750 20
dagger() { # FIRST BETA OUT, the learner RUN/model
    "$lab" vla-data --split train --first "$1" --episodes 600 "${one[@]}" --learner "$4/model" \
        --beta "$2" --out "$3" | tail -n 1
}
dagger 10000 0.5 dagger1.jsonl nav
dagger 20000 0.2 dagger2.jsonl nav
"$lab" train-vla "${nav[@]}" --out nav --resume --stop-at 4000
cp -r nav dagger
for step in 7000 9250; do
    "$lab" train-vla "${nav[@]}" --out nav --resume --stop-at "$step"
    nav_loop nav "$step" 40
done
"$lab" train-vla "${nav[@]}" --out nav --resume
nav_loop nav 12000 100
"$lab" vla-eval --model nav/model --split val --episodes 100 --driver blind "${one[@]}" \
    --out nav/closed-loop-blind.json | tail -n 1

stamp "nav variant: three DAgger rounds"
cat train-1.jsonl dagger1.jsonl dagger1.jsonl dagger2.jsonl dagger2.jsonl > mix1.jsonl
"$lab" train-vla --data mix1.jsonl --val val-1.jsonl --out dagger --resume --stop-at 9000
nav_loop dagger 9000 40
dagger 30000 0.2 dagger3.jsonl dagger
"$lab" train-vla --data mix1.jsonl --val val-1.jsonl --out dagger --resume --stop-at 9750
cat mix1.jsonl dagger3.jsonl dagger3.jsonl > mix2.jsonl
"$lab" train-vla --data mix2.jsonl --val val-1.jsonl --out dagger --resume --steps 14000
nav_loop dagger 14000 100

stamp "nav variant: the single-block side task first"
"$lab" train-vla --data synthetic-side-single:20000 --out curriculum "${p32[@]}" \
    --val-every 100 --checkpoint-every 100 --stop-at 700
"$lab" train-vla "${nav[@]}" --out curriculum --resume --stop-at 2900
nav_loop curriculum 2900 20
python3 "$root/scripts/answer_marginal.py" train-1.jsonl val-1.jsonl nav/model

for w in 6-9 1-4; do
    python3 "$root/scripts/answer_marginal.py" "train-$w.jsonl" "val-$w.jsonl" c/model
done
stamp "done: $out"
