"""The reward-transfer figure and its claims (docs/spec.md section 9), from a ``--figure
transfer`` sweep's summary rows.

Each record of such a sweep scores the run's output three times: ``T`` on the source Garnet,
``T_transfer`` on the successors of Garnet p + 10,000 (same reward and discount) and ``T_gamma``
on the source dynamics with the discount 0.99. An IL line (Classif, Tree, RCAL, RCAL-linear and
their prior variants) is scored with its policy as it is; an IRL line (CSI, CSI-linear, SCIRL,
Proj, MWAL, MMP and their prior variants) with its reward re-optimised exactly on each target.

:func:`check_transfer` answers "does the best IRL reward transfer better than the best IL
policy, and from which H_E?" for each setting and target. At each H_E the best line of each
family is the one with the lowest mean ``T`` on the source (the line one would pick before the
task changes, so that the selection does not use the scores it is tested on), and again the one
with the lowest mean score on the target (each family at its best there). The comparison is
the paired per-Garnet difference ``best IL - best IRL`` of the target's score, with its 95%
Garnet-bootstrap interval (as the paper's claims, :mod:`lfd_torch.experiments.claims`).
:func:`write_transfer_md` writes the table, :func:`plot_transfer` the figure.
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lfd_torch.atomic import atomic_write_bytes
from lfd_torch.experiments.claims import _paired

__all__ = [
    "IRL_LINES",
    "TARGETS",
    "PICKS",
    "is_irl",
    "check_transfer",
    "write_transfer_md",
    "plot_transfer",
]

PathLike = str | os.PathLike[str]

IRL_LINES: tuple[str, ...] = (
    "CSI",
    "CSI-linear",
    "CSI-value",
    "CSI-linear-value",
    "SCIRL",
    "Proj",
    "MWAL",
    "MMP",
)
"""The lines whose output is a reward (re-optimised on a target); the others are policies."""

# score -> (summary column, per-Garnet key, what the target is)
TARGETS: dict[str, tuple[str, str, str]] = {
    "T": ("mean_T", "mean_T", "the source Garnet (no change)"),
    "T_transfer": ("mean_T_transfer", "T_transfer", "other dynamics (Garnet p + 10,000)"),
    "T_gamma": ("mean_T_gamma", "T_gamma", "the discount 0.99"),
}


def is_irl(algo: str) -> bool:
    """Whether the line ``algo`` (``BASE`` or ``BASE+PRIOR...``) outputs a reward."""
    return algo.split("+")[0] in IRL_LINES


def _best(rows: Sequence[dict[str, Any]], column: str) -> dict[str, Any] | None:
    scored = [r for r in rows if r.get(column) is not None]
    return min(scored, key=lambda r: (r[column], r["algo"])) if scored else None


PICKS: dict[str, str] = {
    "source": "chosen on the source's T",
    "target": "chosen on the target's score",
}
"""How each family's best line is chosen: on the source's ``T`` (the line one would pick
before the task changes: the choice does not use the scores it is tested on), or on the score
being compared (each family at its best on the target: an optimistic view of both, which
favours the family with more lines)."""


def check_transfer(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """For each figure, each score of :data:`TARGETS` present and each way of :data:`PICKS`
    (only ``source`` for ``T`` itself, where both are one): an entry with ``figure``,
    ``score``, ``pick``, ``answer`` (the smallest H_E from which the best IRL line is better at
    every larger H_E of the grid, beyond noise; None if there is none) and ``by_h``, a list of
    ``{"H_E", "il", "irl", "il_T", "irl_T", "diff", "low", "high", "verdict"}`` with ``diff`` the
    per-Garnet mean of the score of the best IL line minus that of the best IRL line (positive:
    the reward does better) and ``verdict`` one of ``"IRL better"``, ``"IL better"``, ``"within
    noise"`` (the interval contains 0), or ``"untested"`` (fewer than two Garnets with both)."""
    out: list[dict[str, Any]] = []
    for figure in sorted({r["figure"] for r in rows}):
        mine = [r for r in rows if r["figure"] == figure]
        for score, (column, key, _) in TARGETS.items():
            if not any(r.get(column) is not None for r in mine):
                continue
            for pick in PICKS if score != "T" else ("source",):
                chooser = "mean_T" if pick == "source" else column
                by_h = []
                for h in sorted({r["H_E"] for r in mine}):
                    at = [r for r in mine if r["H_E"] == h and r.get(column) is not None]
                    il = _best([r for r in at if not is_irl(r["algo"])], chooser)
                    irl = _best([r for r in at if is_irl(r["algo"])], chooser)
                    if il is None or irl is None:
                        continue
                    pair = _paired(
                        il.get("per_garnet", {}).get(key), irl.get("per_garnet", {}).get(key)
                    )
                    verdict = "untested"
                    if pair is not None:
                        verdict = (
                            "IRL better"
                            if pair["low"] > 0
                            else "IL better"
                            if pair["high"] < 0
                            else "within noise"
                        )
                    fallback = {"diff": il[column] - irl[column], "low": None, "high": None}
                    by_h.append(
                        {
                            "H_E": h,
                            "il": il["algo"],
                            "irl": irl["algo"],
                            "il_T": il[column],
                            "irl_T": irl[column],
                            **(pair or fallback),
                            "verdict": verdict,
                        }
                    )
                answer = None
                for i in range(len(by_h) - 1, -1, -1):  # the run of wins ending at the top
                    if by_h[i]["verdict"] != "IRL better":
                        break
                    answer = by_h[i]["H_E"]
                out.append(
                    {"figure": figure, "score": score, "pick": pick, "answer": answer, "by_h": by_h}
                )
    return out


def _answer(entry: dict[str, Any]) -> str:
    by_h = entry["by_h"]
    if not by_h:
        return "untested"
    if entry["answer"] is not None:
        return f"yes, from H_E = {entry['answer']}"
    if any(b["verdict"] == "IRL better" for b in by_h):
        wins = ", ".join(str(b["H_E"]) for b in by_h if b["verdict"] == "IRL better")
        return f"not at the largest H_E (IRL better at H_E = {wins} only)"
    if all(b["verdict"] == "IL better" for b in by_h):
        return "no: the best IL policy is better at every H_E"
    return "no: at no H_E beyond noise"


def _num(x: Any) -> str:
    return "" if x is None else f"{x:.3f}"


def _setting(rows: Sequence[dict[str, Any]], figure: int) -> str:
    r = next(r for r in rows if r["figure"] == figure)
    return f"fig {figure} (setting {r.get('setting')}, d={r.get('d')})"


def write_transfer_md(rows: Sequence[dict[str, Any]], path: PathLike) -> Path:
    """The answers of :func:`check_transfer`, their per-H_E numbers and every line's mean
    scores, as markdown, written atomically."""
    entries = check_transfer(rows)
    from lfd_torch.experiments.aggregate import coverage

    covered = coverage(rows)
    algos = {r["algo"] for r in rows}
    n_irl = sum(map(is_irl, algos))
    n_il = len(algos) - n_irl
    lines = [
        "# Reward transfer on Garnets: does the best IRL reward transfer better than the best "
        "IL policy?",
        "",
        "Computed by `lfd_torch.experiments.transfer.check_transfer` from the records; never "
        "edit by hand (rerun `python -m lfd_torch.experiments --figure transfer --report-only`). "
        "Each output is scored on three MDPs with the source reward R_E: the source Garnet "
        "(T), the successors of Garnet p + 10,000 (T'), and the source dynamics with the "
        "discount 0.99 (T_gamma). An IL policy is used as it is; an IRL reward is re-optimised "
        "exactly on each target. At each H_E the best line of each family is chosen in two "
        "ways: on the source's T (the line one would pick before the task changes, so the "
        "choice does not use the scores it is tested on), and on the target's score itself "
        "(each family at its best there: optimistic for both, and more so for the family with "
        "more lines). The difference is the target's score of the best IL line minus that of "
        "the best IRL line, per Garnet (mean over its data sets), with its paired 95% "
        "Garnet-bootstrap interval: positive means that the reward does better, and an "
        f"interval that contains 0 is *within noise*. Lines: {n_irl} IRL, {n_il} IL.",
        "",
        "Records: "
        + "; ".join(
            f"fig {f}: {p} Garnets x {q} data sets ({n} runs)" for f, (p, q, n) in covered.items()
        )
        + ".",
        "",
        "Does the best IRL reward do better than the best IL policy?",
        "",
        "| setting | score | " + " | ".join(PICKS.values()) + " |",
        "| --- | --- | --- | --- |",
    ]
    table = {(e["figure"], e["score"], e["pick"]): e for e in entries}
    for f, score in dict.fromkeys((e["figure"], e["score"]) for e in entries):
        cells = [
            _answer(table[(f, score, pick)]) if (f, score, pick) in table else "(the same)"
            for pick in PICKS
        ]
        lines.append(
            f"| {_setting(rows, f)} | {score}: {TARGETS[score][2]} | " + " | ".join(cells) + " |"
        )
    for e in entries:
        lines += [
            "",
            f"## {_setting(rows, e['figure'])}, {e['score']}: {TARGETS[e['score']][2]}; "
            f"lines {PICKS[e['pick']]}",
            "",
            "| H_E | best IL | best IRL | IL - IRL [95% CI] | verdict |",
            "| --- | --- | --- | --- | --- |",
        ]
        for b in e["by_h"]:
            ci = "" if b["low"] is None else f" [{b['low']:+.3f}, {b['high']:+.3f}]"
            lines.append(
                f"| {b['H_E']} | {b['il']} {_num(b['il_T'])} | {b['irl']} {_num(b['irl_T'])} "
                f"| {b['diff']:+.3f}{ci} | {b['verdict']} |"
            )
    for figure in sorted({r["figure"] for r in rows}):
        mine = [r for r in rows if r["figure"] == figure]
        hs = sorted({r["H_E"] for r in mine})
        lines += [
            "",
            f"## Every line, {_setting(rows, figure)}: mean T / T' / T_gamma",
            "",
            "| line | family | " + " | ".join(f"H_E = {h}" for h in hs) + " |",
            "| --- | --- | " + " | ".join("---" for _ in hs) + " |",
        ]
        for algo in dict.fromkeys(r["algo"] for r in mine):
            cells = []
            for h in hs:
                r = next((r for r in mine if r["algo"] == algo and r["H_E"] == h), None)
                cells.append(
                    "" if r is None else " / ".join(_num(r.get(TARGETS[s][0])) for s in TARGETS)
                )
            family = "IRL" if is_irl(algo) else "IL"
            lines.append(f"| {algo} | {family} | " + " | ".join(cells) + " |")
    return atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


def plot_transfer(rows: Sequence[dict[str, Any]], path: PathLike) -> Path:
    """One row of panels per figure: mean T, T' and T_gamma against H_E (log scale), one line
    per algorithm with its bootstrap band, IRL lines solid and IL lines dashed; a PNG written
    atomically. Raises ``ValueError`` when no row has a transfer score."""
    from matplotlib.figure import Figure

    from lfd_torch.experiments.aggregate import _algo_order, h_axis, line_style

    figures = sorted({r["figure"] for r in rows if r.get("mean_T_transfer") is not None})
    if not figures:
        raise ValueError("no rows with a transfer score: run a sweep with --figure transfer")
    scores = [s for s in TARGETS if any(r.get(TARGETS[s][0]) is not None for r in rows)]
    fig = Figure(figsize=(5 * len(scores) + 2, 3.8 * len(figures)), dpi=100, layout="constrained")
    axes = fig.subplots(len(figures), len(scores), squeeze=False)
    for i, figure in enumerate(figures):
        mine = [r for r in rows if r["figure"] == figure]
        algos = sorted({r["algo"] for r in mine}, key=_algo_order)
        h_all = sorted({r["H_E"] for r in mine})
        for j, score in enumerate(scores):
            ax = axes[i][j]
            column = TARGETS[score][0]
            stat = column.removeprefix("mean_")
            for algo in algos:
                pts = sorted(
                    (r for r in mine if r["algo"] == algo and r.get(column) is not None),
                    key=lambda r: r["H_E"],
                )
                style = {
                    **line_style(algo, algos),
                    "ms": 4,
                    "linestyle": "-" if is_irl(algo) else "--",
                }
                h = [r["H_E"] for r in pts]
                ax.plot(h, [r[column] for r in pts], label=algo, **style)
                low_key = "ci_low" if score == "T" else f"ci_low_{stat}"
                high_key = "ci_high" if score == "T" else f"ci_high_{stat}"
                if all(r.get(low_key) is not None for r in pts):
                    ax.fill_between(
                        h,
                        [r[low_key] for r in pts],
                        [r[high_key] for r in pts],
                        color=style["color"],
                        alpha=0.10,
                        linewidth=0,
                    )
            h_axis(ax, h_all, score, f"{_setting(rows, figure)}: {TARGETS[score][2]}", 9)
        axes[i][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return atomic_write_bytes(path, buf.getvalue())
