"""Two lines of a sweep's records, paired by Garnet: the mean difference of a score at each H_E.

For each figure and H_E, every Garnet's score is averaged over its data sets for line A and for
line B, and the difference A - B is averaged over the Garnets that both lines cover. The 95%
interval resamples Garnets with replacement (the paper's Garnet bootstrap); "lower on" counts the
Garnets where A's score is below B's. Reads ``results.jsonl`` or ``results.jsonl.gz``:

    python scripts/compare_lines.py docs/figures/transfer-value/results.jsonl.gz \\
        CSI-linear-value+state-only SCIRL --score T_transfer
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np


def read(path: Path) -> list[dict]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:  # type: ignore[operator]
        return [json.loads(line) for line in f if line.strip()]


def per_garnet(rows: list[dict], algo: str, score: str) -> dict[tuple[int, int], dict[int, float]]:
    """``{(figure, H_E): {garnet: mean score over its data sets}}`` of one line."""
    acc: dict[tuple[int, int], dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r["algo"] == algo and r.get(score) is not None:
            acc[(r["figure"], r["H_E"])][r["garnet"]].append(float(r[score]))
    return {k: {g: float(np.mean(v)) for g, v in d.items()} for k, d in acc.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("records", type=Path, help="results.jsonl or results.jsonl.gz")
    parser.add_argument("a", help="line A, e.g. CSI-linear-value+state-only")
    parser.add_argument("b", help="line B, e.g. SCIRL")
    parser.add_argument("--score", default="T", help="T, T_transfer or T_gamma")
    parser.add_argument("--resamples", type=int, default=10_000)
    args = parser.parse_args()
    rows = read(args.records)
    a, b = per_garnet(rows, args.a, args.score), per_garnet(rows, args.b, args.score)
    if not a or not b:
        missing = args.a if not a else args.b
        print(f"error: no {args.score} records of {missing!r} in {args.records}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(0)
    print(f"{args.score}: {args.a} - {args.b}, paired by Garnet")
    print("figure | H_E | Garnets | mean A | mean B | A - B [95%] | A lower on")
    for key in sorted(set(a) & set(b)):
        garnets = sorted(set(a[key]) & set(b[key]))
        va = np.array([a[key][g] for g in garnets])
        vb = np.array([b[key][g] for g in garnets])
        d = va - vb
        means = d[rng.integers(0, len(d), size=(args.resamples, len(d)))].mean(1)
        lo, hi = np.quantile(means, [0.025, 0.975])
        print(
            f"{key[0]} | {key[1]} | {len(d)} | {va.mean():.3f} | {vb.mean():.3f} | "
            f"{d.mean():+.3f} [{lo:+.3f}, {hi:+.3f}] | {int((d < 0).sum())}/{len(d)}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
