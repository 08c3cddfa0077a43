#!/usr/bin/env python3
"""The tables of study/README.md's trained-VLA section, from one driver's folder of
scripts/vla-study.sh: the selected heads' Cohen's d against the shuffled-label control, their
I_diag rank, the labels' counts, and the detector against the baselines on the test split.

    python3 scripts/vla_study_summary.py OUT_DIR/watch > summary.md
"""
import glob
import json
import os
import statistics
import sys


def load(path):
    with open(path) as f:
        return json.load(f)


def head_key(head):
    """A head as "layer,head" (the JSON files write "l,h" or [l, h])."""
    return head if isinstance(head, str) else f"{head[0]},{head[1]}"


def label_counts(path):
    steps = {0: 0, 1: 0, -1: 0}
    categories = {}
    with open(path) as f:
        for line in f:
            row = json.loads(line)
            steps[row["gt_label"]] += 1
            categories[row["episode_id"]] = row["category"]
    per_cat = {}
    for c in categories.values():
        per_cat[c] = per_cat.get(c, 0) + 1
    return steps, per_cat


def main(d):
    heads = load(os.path.join(d, "heads.json"))
    k = heads["k"]
    ranking = heads["ranking"]
    real = [h["d"] for h in ranking]
    controls = []
    for kind, pattern in (("shuffled", "heads-shuffled-*.json"), ("shuffled within each step index", "heads-within-step-*.json")):
        for i, p in enumerate(sorted(glob.glob(os.path.join(d, pattern))), 1):
            controls.append((f"{kind}, seed {i}", [h["d"] for h in load(p)["ranking"]]))
    print(f"## {os.path.basename(os.path.normpath(d))}\n")
    for split in ("val", "test"):
        steps, cats = label_counts(os.path.join(d, f"labels-{split}.jsonl"))
        print(
            f"- labels ({split}): {steps[0]} normal, {steps[1]} anomaly, {steps[-1]} unlabelled steps; "
            + ", ".join(f"{c} {n}" for c, n in sorted(cats.items()))
            + " episodes"
        )
    print()
    print("| | top-1 d | mean d of the top K | mean d of all heads |")
    print("|---|---|---|---|")
    print(f"| labels (K = {k}) | {real[0]:.3f} | {statistics.mean(real[:k]):.3f} | {statistics.mean(real):.3f} |")
    for name, s in controls:
        print(f"| {name} | {s[0]:.3f} | {statistics.mean(s[:k]):.3f} | {statistics.mean(s):.3f} |")
    print()
    htmp_path = os.path.join(d, "htmp.json")
    if os.path.exists(htmp_path):
        htmp = load(htmp_path)
        order = [head_key(e["head"]) for e in htmp["ranking"]]
        scores = {head_key(e["head"]): e["score"] for e in htmp["ranking"]}
        print(f"I_diag over {htmp['episodes']} SPL = 1 episodes (top {htmp['top_k']} are H_tmp):\n")
        print("| head (by d) | d | I_diag | I_diag rank |")
        print("|---|---|---|---|")
        for h in ranking[:max(k, 3)]:
            key = head_key(h["head"])
            rank = order.index(key) + 1 if key in order else "-"
            print(f"| {key} | {h['d']:.3f} | {scores.get(key, float('nan')):.4f} | {rank} of {len(order)} |")
        print(f"\nI_diag of all heads: {min(scores.values()):.4f}–{max(scores.values()):.4f}\n")
    best = load(os.path.join(d, "best_config.json"))
    print("best config (validation): " + json.dumps({x: best[x] for x in best if x not in ("head_order",)}) + "\n")
    for split in ("val", "test"):
        cmp = load(os.path.join(d, f"compare-{split}.json"))
        print(f"{split}: {cmp['episodes']} episodes, {cmp['steps']} steps\n")
        print("| method | EDR | FER | Gap | delay (steps) | N→A F1 (latched) |")
        print("|---|---|---|---|---|---|")
        for row in cmp["rows"]:
            a = row["all"]
            na = row["by_category"].get("normal_to_anomaly", {})
            lat = a["latency_mean"]
            f1 = na.get("latched", {}).get("f1")
            print(
                f"| {row['method']} | {100 * a['edr']:.1f} % | {100 * a['fer']:.1f} % | {100 * a['gap']:.1f} % | "
                + (f"{lat:.1f}" if lat is not None else "-")
                + " | "
                + (f"{100 * f1:.1f} %" if f1 is not None else "-")
                + " |"
            )
        print()


if __name__ == "__main__":
    main(sys.argv[1])
