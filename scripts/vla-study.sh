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
# Environment: STUDY_DRIVERS (default "model watch"), CONTROLS (shuffled-label seeds, default 5),
# ROUTE_LANDMARKS and WORLD_LANDMARKS (the episodes, as the model was trained on them: defaults 3
# and 6-9, those of lab/models/vla-tiny; see `vla-data --route-landmarks --world-landmarks`).
set -euo pipefail

model=${1:?usage: scripts/vla-study.sh MODEL_DIR OUT_DIR [NAV_EPISODES] [STUDY_EPISODES]}
out=${2:?usage: scripts/vla-study.sh MODEL_DIR OUT_DIR [NAV_EPISODES] [STUDY_EPISODES]}
nav=${3:-200}
study_n=${4:-200}
controls=${CONTROLS:-5}
route=(--route-landmarks "${ROUTE_LANDMARKS:-3}" --world-landmarks "${WORLD_LANDMARKS:-6-9}")

root=$(cd "$(dirname "$0")/.." && pwd)
cargo build --release --locked -p navheads-server -p navheads-lab --manifest-path "$root/Cargo.toml" >&2
lab="$root/target/release/navheads-lab"
navheads="$root/target/release/navheads"
mkdir -p "$out"
stamp() { echo "== $(date -u +%H:%M:%S) $*" >&2; }

# 1. Navigation on held-out test worlds: the model, the same model blind, the expert.
for driver in model blind expert; do
    stamp "vla-eval test, $driver"
    args=(--split test --episodes "$nav" --driver "$driver" "${route[@]}" --out "$out/nav-$driver.json")
    [ "$driver" = expert ] || args+=(--model "$model")
    "$lab" vla-eval "${args[@]}" | tail -n 4
done

# 2. The study, once per driver of the logged episodes: `model` (the checkpoint drives, as in the
# paper) and `watch` (the expert drives and the checkpoint answers every step unobeyed: its
# attention on trajectories whose lost phases are only the injected ones).
for driver in ${STUDY_DRIVERS:-model watch}; do
    d="$out/$driver"
    mkdir -p "$d"
    for split in val test; do
        stamp "vla-eval $split, $driver, mixed deviations, every head logged"
        rm -rf "$d/logs-$split"
        "$lab" vla-eval --model "$model" --driver "$driver" --split "$split" --episodes "$study_n" "${route[@]}" \
            --deviation mixed --log-heads "$d/logs-$split" --out "$d/episodes-$split.json" | tail -n 4
        stamp "study label $split ($driver)"
        "$navheads" study label --episodes "$d/logs-$split/sim.json.gz" --logs "$d/logs-$split" \
            --out "$d/labels-$split.jsonl"
    done

    v=(--logs "$d/logs-val" --labels "$d/labels-val.jsonl")
    stamp "study htmp (validation, $driver)"
    RUST_BACKTRACE=0 "$navheads" study htmp --logs "$d/logs-val" --out "$d/htmp.json" ||
        echo "htmp: no I_diag ranking (see above)" >&2
    stamp "study select (validation, $driver)"
    "$navheads" study select "${v[@]}" --out "$d/heads.json"
    for seed in $(seq 1 "$controls"); do
        stamp "study select, shuffled labels, seed $seed ($driver)"
        "$navheads" study select "${v[@]}" --shuffle-labels "$seed" \
            --out "$d/heads-shuffled-$seed.json" | tail -n 1
        "$navheads" study select "${v[@]}" --shuffle-labels "$seed" --within-step \
            --out "$d/heads-within-step-$seed.json" | tail -n 1
    done
    stamp "study sweep (validation, $driver)"
    "$navheads" study sweep "${v[@]}" --heads "$d/heads.json" --out "$d/best_config.json" \
        --table "$d/sweep.csv"
    stamp "study compare (validation, the sweep's own episodes, $driver)"
    "$navheads" study compare "${v[@]}" --config "$d/best_config.json" \
        --out-md "$d/compare-val.md" --out-json "$d/compare-val.json"

    t=(--logs "$d/logs-test" --labels "$d/labels-test.jsonl")
    stamp "study compare (test, $driver)"
    "$navheads" study compare "${t[@]}" --config "$d/best_config.json" \
        --out-md "$d/compare-test.md" --out-json "$d/compare-test.json"
    stamp "study report (test, $driver)"
    "$navheads" study report "${t[@]}" --heads "$d/heads.json" --config "$d/best_config.json" \
        --out "$d/report"
    python3 "$root/scripts/vla_study_summary.py" "$d" > "$d/summary.md"
    cat "$d/summary.md"
done
stamp "done: $out"
