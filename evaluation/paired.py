#!/usr/bin/env python3
"""Paired differences between rows of one `safepicking eval --json` file.

usage: evaluation/paired.py FILE.json A[,A2...] B[,B2...]

A and B name rows by method (exactly, or a unique substring such as
`fusion-b128-l2-seed1`); several names on one side are averaged per pile
first (the mean of two training seeds, say). Prints, for translation and
velocity, the mean of A minus B over the piles both sides have, its 95 %
interval (normal approximation, as `eval`) and the change relative to B's
mean. EVALUATION.md's "two seeds' mean" rows were made with it.
"""
import json
import math
import sys


def pick(rows, spec):
    out = []
    for name in spec.split(","):
        hits = [r for r in rows if r["method"] == name] or [
            r for r in rows if name in r["method"]
        ]
        if len(hits) != 1:
            sys.exit(f"{name!r} matches {[r['method'] for r in hits]}: name one row")
        out.append(hits[0])
    return out


def per_pile(side, key):
    tables = [{r["seed"]: r[key] for r in row["results"]} for row in side]
    seeds = set.intersection(*(set(t) for t in tables))
    return {s: sum(t[s] for t in tables) / len(tables) for s in seeds}


def paired(rows, a, b, key):
    pa, pb = per_pile(pick(rows, a), key), per_pile(pick(rows, b), key)
    seeds = sorted(set(pa) & set(pb))
    if len(seeds) < 2:
        sys.exit(f"{len(seeds)} common piles: nothing to compare")
    diff = [pa[s] - pb[s] for s in seeds]
    n = len(diff)
    mean = sum(diff) / n
    sd = math.sqrt(sum((d - mean) ** 2 for d in diff) / (n - 1))
    base = sum(pb[s] for s in seeds) / n
    return n, mean, 1.96 * sd / math.sqrt(n), mean / base if base else 0.0


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    rows = json.load(open(sys.argv[1]))
    for key in ("translation", "velocity"):
        n, mean, ci, change = paired(rows, sys.argv[2], sys.argv[3], key)
        print(f"{key}: {mean:+.3f} ± {ci:.3f} ({100 * change:+.1f} %) over {n} piles")


if __name__ == "__main__":
    main()
