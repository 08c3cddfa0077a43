#!/usr/bin/env bash
# The trained VLA, measured: does it navigate (model / blind / expert on the test split), and the
# paper's study on its own attention (label → htmp → select → shuffled-label control → sweep on the
# validation split; compare and report on the test split).
#
#   scripts/vla-study.sh MODEL_DIR OUT_DIR [NAV_EPISODES] [STUDY_EPISODES]
#
# MODEL_DIR: a VILA-layout checkpoint (e.g. lab/models/vla-tiny). Defaults: 200 test episodes per
# driver, 200 episodes per study split (deviation `mixed`: each episode clean, a forced wrong turn
# or a push, drawn from its seed). Selection and the sweep see only validation seeds; the test
# seeds are read once, by `compare` and `report`. Release binaries are built first.
set -euo pipefail

model=${1:?usage: scripts/vla-study.sh MODEL_DIR OUT_DIR [NAV_EPISODES] [STUDY_EPISODES]}
out=${2:?usage: scripts/vla-study.sh MODEL_DIR OUT_DIR [NAV_EPISODES] [STUDY_EPISODES]}
nav=${3:-200}
study_n=${4:-200}
controls=${CONTROLS:-5}

root=$(cd "$(dirname "$0")/.." && pwd)
cargo build --release --locked -p navheads-server -p navheads-lab --manifest-path "$root/Cargo.toml" >&2
lab="$root/target/release/navheads-lab"
navheads="$root/target/release/navheads"
mkdir -p "$out"
stamp() { echo "== $(date -u +%H:%M:%S) $*" >&2; }

# 1. Navigation on held-out test worlds: the model, the same model blind, the expert.
for driver in model blind expert; do
    stamp "vla-eval test, $driver"
    args=(--split test --episodes "$nav" --driver "$driver" --out "$out/nav-$driver.json")
    [ "$driver" = expert ] || args+=(--model "$model")
    "$lab" vla-eval "${args[@]}" | tail -n 4
done

# 2. Logs of every head on deviated episodes: validation for selection, test for the comparison.
for split in val test; do
    stamp "vla-eval $split, mixed deviations, every head logged"
    rm -rf "$out/logs-$split"
    "$lab" vla-eval --model "$model" --split "$split" --episodes "$study_n" --deviation mixed \
        --log-heads "$out/logs-$split" --out "$out/study-$split.json" | tail -n 4
    stamp "study label $split"
    "$navheads" study label --episodes "$out/logs-$split/sim.json.gz" --logs "$out/logs-$split" \
        --out "$out/labels-$split.jsonl"
done

v=(--logs "$out/logs-val" --labels "$out/labels-val.jsonl")
stamp "study htmp (validation)"
RUST_BACKTRACE=0 "$navheads" study htmp --logs "$out/logs-val" --out "$out/htmp.json" ||
    echo "htmp: no I_diag ranking (see above)" >&2
stamp "study select (validation)"
"$navheads" study select "${v[@]}" --out "$out/heads.json"
for seed in $(seq 1 "$controls"); do
    stamp "study select, shuffled labels, seed $seed"
    "$navheads" study select "${v[@]}" --shuffle-labels "$seed" --out "$out/heads-shuffled-$seed.json" |
        tail -n 1
done
stamp "study sweep (validation)"
"$navheads" study sweep "${v[@]}" --heads "$out/heads.json" --out "$out/best_config.json" \
    --table "$out/sweep.csv"
stamp "study compare (validation, the sweep's own episodes)"
"$navheads" study compare "${v[@]}" --config "$out/best_config.json" --out-md "$out/compare-val.md" \
    --out-json "$out/compare-val.json"

t=(--logs "$out/logs-test" --labels "$out/labels-test.jsonl")
stamp "study compare (test)"
"$navheads" study compare "${t[@]}" --config "$out/best_config.json" --out-md "$out/compare-test.md" \
    --out-json "$out/compare-test.json"
stamp "study report (test)"
"$navheads" study report "${t[@]}" --heads "$out/heads.json" --config "$out/best_config.json" \
    --out "$out/report"
stamp "done: $out"
