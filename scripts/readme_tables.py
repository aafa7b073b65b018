"""Markdown tables of a sweep for the README: coverage, mean T, mean seconds and the claims.

Reads ``OUT/results.jsonl`` (the records, any part of a sweep; ``OUT/results.jsonl.gz`` when
that is what there is, as in ``docs/figures/paper-v1``) and prints, per figure present:
the Garnets and data sets the numbers rest on, mean T over every (Garnet, data set, H_E) of the
grid, mean learner seconds per run, then the claims' verdicts as ``check_claims`` computes them.

    python scripts/readme_tables.py runs/bridging-paper
    python scripts/readme_tables.py docs/figures/paper
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

from lfd_torch.experiments.aggregate import (
    check_claims,
    coverage,
    load_records,
    records_file,
    summarize,
)
from lfd_torch.experiments.figures import ALGORITHMS, FIGURES


def _table(rows: list[dict], column: str, digits: int) -> list[str]:
    by_cell: dict[tuple[int, str], list[float]] = defaultdict(list)
    for r in rows:
        if r.get(column) is not None:
            by_cell[(int(r["figure"]), r["algo"])].append(float(r[column]))
    figures = sorted({f for f, _ in by_cell})
    algos = [a for a in ALGORITHMS if any((f, a) in by_cell for f in figures)]
    out = ["| figure | " + " | ".join(algos) + " |", "|---" * (len(algos) + 1) + "|"]
    for f in figures:
        cells = []
        for a in algos:
            v = by_cell.get((f, a))
            cells.append(f"{sum(v) / len(v):.{digits}f}" if v else "")
        out.append(f"| {f} (setting {FIGURES[f].setting}) | " + " | ".join(cells) + " |")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="a sweep's output directory")
    args = parser.parse_args()
    rows = summarize(load_records(records_file(args.out)))
    print("Coverage:")
    for f, (p, q, n) in coverage(rows).items():
        print(f"- fig {f}: {p} Garnets x {q} data sets, {n} learner runs")
    print("\nMean T over the H_E grid (mean of the per-H_E means):\n")
    print("\n".join(_table(rows, "mean_T", 3)))
    print("\nMean seconds per run (the learner only):\n")
    print("\n".join(_table(rows, "mean_seconds", 3)))
    print("\n| claim | verdict |\n|---|---|")
    for c in check_claims(rows):
        print(f"| {c['id']}. {c['claim'].split(':')[0]} | {c['verdict']} |")


if __name__ == "__main__":
    main()
