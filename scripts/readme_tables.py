"""Markdown tables of a sweep for the docs: coverage, mean T, mean seconds and the claims.

Reads ``OUT/results.jsonl`` (the records, any part of a sweep; ``OUT/results.jsonl.gz`` when
that is what there is, as in ``docs/figures/paper-v1``) and prints, per figure present:
the Garnets and data sets the numbers rest on, mean T over every (Garnet, data set, H_E) of the
grid, mean learner seconds per run, then the claims' verdicts as ``check_claims`` computes them.
Every line the records hold gets a column (the nine algorithms, then lines such as
``CSI+state-only``).

``--compare OLD`` puts a second sweep beside the first: each cell reads ``new (old)``, and the
claims become one row per part of the first with the second's result for the same test (the
same text: part ids follow the figures present), the parts whose result changed marked.

    python scripts/readme_tables.py runs/bridging-paper
    python scripts/readme_tables.py runs/bridging-paper --compare docs/figures/paper-v1
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lfd_torch.experiments.aggregate import (
    check_claims,
    coverage,
    load_records,
    records_file,
    summarize,
)
from lfd_torch.experiments.figures import ALGORITHMS, FIGURES

Cells = dict[tuple[int, str], float]


def _means(rows: Sequence[dict[str, Any]], column: str) -> Cells:
    """Mean of ``column`` per (figure, line) over the summary rows that have it."""
    by_cell: dict[tuple[int, str], list[float]] = defaultdict(list)
    for r in rows:
        if r.get(column) is not None:
            by_cell[(int(r["figure"]), r["algo"])].append(float(r[column]))
    return {k: sum(v) / len(v) for k, v in by_cell.items()}


def _lines(*cells: Cells) -> list[str]:
    """The lines present, the nine algorithms in their order first, then the others sorted."""
    present = {a for c in cells for _, a in c}
    return [a for a in ALGORITHMS if a in present] + sorted(present - set(ALGORITHMS))


def _table(new: Cells, digits: int, old: Cells | None = None) -> list[str]:
    """One row per figure of ``new``, one column per line of either; ``new (old)`` cells."""
    figures = sorted({f for f, _ in new})
    algos = _lines(new, *([old] if old is not None else []))
    out = ["| figure | " + " | ".join(algos) + " |", "|---" * (len(algos) + 1) + "|"]
    for f in figures:
        cells = []
        for a in algos:
            v = new.get((f, a))
            text = "" if v is None else f"{v:.{digits}f}"
            if old is not None and (f, a) in old:
                text = f"{text} ({old[(f, a)]:.{digits}f})".strip()
            cells.append(text)
        out.append(f"| {f} (setting {FIGURES[f].setting}) | " + " | ".join(cells) + " |")
    return out


def _result(part: dict[str, Any]) -> str:
    result = {True: "holds", False: "fails", None: "not tested"}[part["holds"]]
    return result + (" (within noise)" if part.get("margin") == "within noise" else "")


def _claims_table(new: list[dict[str, Any]], old: list[dict[str, Any]] | None) -> list[str]:
    if old is None:
        out = ["| claim | verdict |", "|---|---|"]
        return out + [f"| {c['id']}. {c['claim'].split(':')[0]} | {c['verdict']} |" for c in new]
    # paired by what a part tests, which names its figure: claim 5 numbers its parts by the
    # figures present, so the same id can test another figure in the other sweep
    before = {p["part"]: p for c in old for p in c["parts"]}
    out = ["| part | test | new | old |", "|---|---|---|---|"]
    for c in new:
        for p in c["parts"]:
            was = before.get(p["part"])
            now, then = _result(p), ("" if was is None else _result(was))
            mark = "**" if was is not None and was["holds"] != p["holds"] else ""
            out.append(f"| {p['id']} | {p['part']} | {mark}{now}{mark} | {then} |")
    return out


def report(out: Path, compare: Path | None = None) -> str:
    """The markdown of ``out``'s records, beside ``compare``'s when given."""
    rows = summarize(load_records(records_file(out)))
    old_rows = None if compare is None else summarize(load_records(records_file(compare)))
    lines = ["Coverage:"]
    for f, (p, q, n) in coverage(rows).items():
        lines.append(f"- fig {f}: {p} Garnets x {q} data sets, {n} learner runs")
    if old_rows is not None:
        lines.append("\nCells read `new (old)`: this sweep, then the compared one.")
    for column, what in (
        ("mean_T", "Mean T over the H_E grid (mean of the per-H_E means)"),
        ("mean_seconds", "Mean seconds per run (the learner only)"),
    ):
        old = None if old_rows is None else _means(old_rows, column)
        lines += [f"\n{what}:\n", *_table(_means(rows, column), 3, old)]
    old_claims = None if old_rows is None else check_claims(old_rows)
    lines += ["", *_claims_table(check_claims(rows), old_claims)]
    if old_claims is not None:
        lines.append("\n(bold: the part's result changed.)")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="a sweep's output directory")
    parser.add_argument(
        "--compare", type=Path, default=None, metavar="OLD", help="a second sweep to put beside"
    )
    args = parser.parse_args()
    print(report(args.out, args.compare))


if __name__ == "__main__":
    main()
