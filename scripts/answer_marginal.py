#!/usr/bin/env python3
"""The validation loss of a model that ignores its input: every answer predicted with its frequency
among the training labels. `train-vla`'s val_loss is the mean cross-entropy per answer token (the
reply and its <|eot_id|>), so the baseline is sum(-ln p(answer)) / sum(tokens) over the same
samples; the constant answer's exact-answer accuracy is the share of the most frequent label.

    scripts/answer_marginal.py TRAIN.jsonl VAL.jsonl MODEL_DIR [N]

TRAIN and VAL are `navheads-lab vla-data` manifests (several TRAIN files may be joined with
commas), MODEL_DIR a checkpoint whose llm/tokenizer.json counts the tokens, N the validation
samples `train-vla` scores (its first 64 by default). Needs PyPI `tokenizers`.
"""
import collections
import json
import math
import sys

from tokenizers import Tokenizer


def answers(path):
    for line in open(path):
        if line.strip():
            for step in json.loads(line)["steps"]:
                yield step["answer"]


def main():
    if len(sys.argv) not in (4, 5):
        sys.exit(__doc__)
    train = collections.Counter(a for p in sys.argv[1].split(",") for a in answers(p))
    n = int(sys.argv[4]) if len(sys.argv) == 5 else 64
    val = list(answers(sys.argv[2]))[:n]
    tok = Tokenizer.from_file(f"{sys.argv[3]}/llm/tokenizer.json")
    total = sum(train.values())
    nll = sum(-math.log(train[a] / total) for a in val if train[a])
    unseen = sum(1 for a in val if not train[a])
    tokens = sum(len(tok.encode(a, add_special_tokens=False).ids) + 1 for a in val)
    top, count = collections.Counter(val).most_common(1)[0]
    best_constant = max(sum(1 for a in val if a == t) for t in train)
    print(f"{len(val)} validation samples, {tokens} answer tokens: marginal loss {nll / tokens:.4f} nats per token"
          + (f" ({unseen} answers never seen in training left out)" if unseen else ""))
    print(f"most frequent validation answer: {top!r} ({count} of {len(val)}); "
          f"best constant answer: {best_constant / len(val):.1%} exact")


if __name__ == "__main__":
    main()
