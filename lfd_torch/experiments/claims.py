"""The paper's five claims (SPEC section 8) tested against the summary rows of a sweep.

``check_claims`` turns each claim into parts with explicit rules: each directional comparison
is the paired per-Garnet difference with its 95% Garnet-bootstrap interval, marked *within
noise* when that does not clear 0 on the verdict's side; the module-level thresholds below are
printed in every part that uses them. ``write_claims_md`` writes ``claims.md``. The verdicts are
computed from the records, never edited by hand: rerun
:func:`lfd_torch.experiments.aggregate.write_all` instead.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lfd_torch.atomic import atomic_write_bytes
from lfd_torch.experiments.figures import FIGURES

__all__ = [
    "MATCH_TOL",
    "UNCHANGED_TOL",
    "IRL_SCORE",
    "MATCHING",
    "IRL_ALL",
    "check_claims",
    "write_claims_md",
]

PathLike = str | os.PathLike[str]

BOOTSTRAP_SAMPLES = 2000
"""Resamples of the Garnets behind each paired interval (as the summary's ``ci_low`` /
``ci_high``)."""
CI_LEVEL = 0.95


def _finite(x: Any) -> float | None:
    """``x`` as a float, or None when absent, null, NaN or infinite."""
    if x is None:
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# The paper states its claims in words; these tolerances are this project's choices (the paper
# gives none), printed in every part that uses them.
MATCH_TOL = 0.20
""""Same performance": ``|T_RCAL - T_CSI| <= MATCH_TOL * T_CSI`` (claims 1, 3), and MMP / MWAL
at most ``MATCH_TOL`` above the better of CSI / SCIRL at the largest H_E (claim 1)."""
UNCHANGED_TOL = 0.20
""""Tree and Classif unchanged" from Fig. 7 to Fig. 8: ``|T_8 - T_7| <= UNCHANGED_TOL * T_7``."""

IRL_SCORE = ("CSI", "SCIRL")  # the score-based IRL algorithms of the paper
MATCHING = ("Proj", "MWAL", "MMP")  # the trajectory-matching family
IRL_ALL = IRL_SCORE + MATCHING


class _Rows:
    """``mean_T`` / ``std_A`` / ``mean_seconds`` looked up by (figure, algo, H_E)."""

    def __init__(self, rows: Sequence[dict[str, Any]]) -> None:
        self.cells = {(r["figure"], r["algo"], r["H_E"]): r for r in rows}
        self.figures = sorted({r["figure"] for r in rows})

    def h_values(self, figure: int, algo: str, stat: str) -> set[int]:
        return {
            h
            for (f, a, h), r in self.cells.items()
            if f == figure and a == algo and _finite(r.get(stat)) is not None
        }

    def common_h(self, figure: int, algos: Sequence[str], stat: str) -> tuple[list[int], list[str]]:
        """H_E values where every algorithm of ``algos`` has ``stat``, and what is missing."""
        if figure not in self.figures:
            return [], [f"fig {figure}"]
        sets = {a: self.h_values(figure, a, stat) for a in algos}
        missing = [f"fig {figure} {a}" for a, s in sets.items() if not s]
        if missing:
            return [], missing
        common = sorted(set.intersection(*sets.values()))
        return common, ([] if common else [f"fig {figure} common H_E of {', '.join(algos)}"])

    def at(self, figure: int, algo: str, h: int, stat: str) -> float:
        return float(self.cells[(figure, algo, h)][stat])

    def avg(self, figure: int, algo: str, hs: Sequence[int], stat: str) -> float:
        return float(np.mean([self.at(figure, algo, h, stat) for h in hs]))

    def per_garnet(
        self, figure: int, algo: str, hs: Sequence[int], stat: str
    ) -> dict[int, float] | None:
        """Per Garnet, ``stat`` averaged over ``hs`` (Garnets present at every one of them);
        None when the rows carry no per-Garnet values (summary rows read back from a CSV)."""
        tables = [self.cells[(figure, algo, h)].get("per_garnet", {}).get(stat) for h in hs]
        if any(t is None for t in tables) or not tables:
            return None
        shared = set.intersection(*(set(t) for t in tables))
        return {p: float(np.mean([t[p] for t in tables])) for p in sorted(shared)}


def _paired(a: dict[int, float] | None, b: dict[int, float] | None) -> dict[str, Any] | None:
    """The mean over shared Garnets of ``a_p - b_p`` and its 95% percentile bootstrap interval
    (Garnets resampled with replacement, ``BOOTSTRAP_SAMPLES`` times, a fixed seed); None
    without per-Garnet values or with fewer than two shared Garnets."""
    if a is None or b is None:
        return None
    shared = sorted(set(a) & set(b))
    if len(shared) < 2:
        return None
    d = np.array([a[p] - b[p] for p in shared])
    idx = np.random.default_rng(0).integers(0, len(d), size=(BOOTSTRAP_SAMPLES, len(d)))
    alpha = (1.0 - CI_LEVEL) / 2.0
    low, high = np.quantile(d[idx].mean(axis=1), [alpha, 1.0 - alpha])
    return {"diff": float(d.mean()), "low": float(low), "high": float(high), "n": len(shared)}


def _margin(pair: dict[str, Any] | None, label: str, sign: int) -> tuple[str | None, str]:
    """``clear`` when the paired interval of ``label`` (a difference) lies on the side the
    verdict says (``sign`` -1: below 0, +1: above 0), ``within noise`` otherwise (it contains
    0, or the shared Garnets point the other way); and the text that reports it."""
    if pair is None:
        return None, ""
    clear = pair["high"] < 0 if sign < 0 else pair["low"] > 0
    return ("clear" if clear else "within noise"), (
        f"; {label}: {pair['diff']:.3g}, paired 95% CI [{pair['low']:.3g}, {pair['high']:.3g}] "
        f"over {pair['n']} Garnets"
    )


Part = dict[str, Any]


def _part(
    name: str,
    holds: bool | None,
    numbers: str,
    missing: Sequence[str] = (),
    margin: str | None = None,
) -> Part:
    return {
        "part": name,
        "holds": holds,
        "numbers": numbers,
        "missing": list(missing),
        "margin": margin,
    }


def _untested(name: str, missing: Sequence[str]) -> Part:
    return _part(name, None, "", missing)


def _fmt(values: dict[str, float], unit: str = "") -> str:
    return ", ".join(f"{k} {v:.3g}{unit}" for k, v in values.items())


def _hs(hs: Sequence[int]) -> str:
    return f"H_E {hs[0]}" if len(hs) == 1 else f"avg over H_E {{{', '.join(map(str, hs))}}}"


def _averages(
    rs: _Rows, figure: int, algos: Sequence[str], stat: str = "mean_T"
) -> tuple[dict[str, float] | None, list[int], list[str]]:
    hs, missing = rs.common_h(figure, algos, stat)
    if missing:
        return None, [], missing
    return {a: rs.avg(figure, a, hs, stat) for a in algos}, hs, []


def _below(
    rs: _Rows,
    name: str,
    figure: int,
    low: Sequence[str],
    high: Sequence[str],
    stat: str = "mean_T",
    unit: str = "",
    at_h: int | None = None,
) -> Part:
    """Every algorithm of ``low`` strictly below every one of ``high`` (max < min), ``stat``
    averaged over the H_E values they share (or at ``at_h`` only). Margin: when it holds, every
    (low, high) pair's paired Garnet-bootstrap interval of the difference, and the least clear
    one (the highest upper end) is reported; when it fails, the pair that fails it (the highest
    of ``low`` against the lowest of ``high``)."""
    algos = [*low, *high]
    hs, missing = rs.common_h(figure, algos, stat)
    if not missing and at_h is not None:
        hs = [at_h] if at_h in hs else []
        missing = [] if hs else [f"fig {figure} H_E {at_h} for {', '.join(algos)}"]
    if missing:
        return _untested(name, missing)
    vals = {a: rs.avg(figure, a, hs, stat) for a in algos}
    lo, hi = {a: vals[a] for a in low}, {a: vals[a] for a in high}
    top, bottom = max(lo, key=lo.__getitem__), min(hi, key=hi.__getitem__)
    holds = lo[top] < hi[bottom]
    if not holds:  # the failing pair decides
        pairs = [(top, bottom)]
    else:  # every pair must be below: the least clear one decides
        pairs = [(a, b) for a in low for b in high]
    tests = [
        (a, b, _paired(rs.per_garnet(figure, a, hs, stat), rs.per_garnet(figure, b, hs, stat)))
        for a, b in pairs
    ]
    a, b, pair = max(tests, key=lambda t: -math.inf if t[2] is None else t[2]["high"])
    margin, text = _margin(pair, f"{a} - {b}", -1 if holds else 1)
    where = f"H_E {at_h}" if at_h is not None else _hs(hs)
    return _part(
        name,
        holds,
        f"fig {figure}, {stat}, {where}: {_fmt(lo, unit)} vs {_fmt(hi, unit)}{text}",
        margin=margin,
    )


def _within(rs: _Rows, name: str, figure: int, algo: str, ref: str, tol: float) -> Part:
    """``|T_algo - T_ref| <= tol * T_ref``, T averaged over the shared H_E values."""
    vals, hs, missing = _averages(rs, figure, [algo, ref])
    if vals is None:
        return _untested(name, missing)
    gap = abs(vals[algo] - vals[ref])
    rel = gap / vals[ref] if vals[ref] > 0 else (0.0 if gap == 0 else math.inf)
    return _part(
        name,
        rel <= tol,
        f"fig {figure}, mean_T, {_hs(hs)}: {_fmt(vals)} "
        f"(relative gap {rel:.0%}, tolerance {tol:.0%})",
    )


def _across(
    rs: _Rows,
    name: str,
    algo: str,
    fig_a: int,
    fig_b: int,
    test: Callable[[float, float], bool],
    rule: str,
    paired: bool = True,
) -> Part:
    """``test(T in fig_a, T in fig_b)`` for one algorithm, T averaged over the H_E both share;
    with ``paired`` (a test of direction), the paired Garnet-bootstrap interval of
    ``T(fig_b) - T(fig_a)`` over the Garnets both figures hold gives the margin."""
    hs_a, miss_a = rs.common_h(fig_a, [algo], "mean_T")
    hs_b, miss_b = rs.common_h(fig_b, [algo], "mean_T")
    if miss_a or miss_b:
        return _untested(name, miss_a + miss_b)
    hs = sorted(set(hs_a) & set(hs_b))
    if not hs:
        return _untested(name, [f"H_E shared by fig {fig_a} and fig {fig_b} for {algo}"])
    t_a, t_b = rs.avg(fig_a, algo, hs, "mean_T"), rs.avg(fig_b, algo, hs, "mean_T")
    g_a, g_b = rs.per_garnet(fig_a, algo, hs, "mean_T"), rs.per_garnet(fig_b, algo, hs, "mean_T")
    on = ""
    if g_a is not None and g_b is not None and set(g_a) != set(g_b):
        # a partial sweep: the two figures hold different Garnets; compare them on those both
        # hold, or a difference of Garnets would pass for a difference of settings
        shared = sorted(set(g_a) & set(g_b))
        if not shared:
            return _untested(name, [f"Garnets shared by fig {fig_a} and fig {fig_b} for {algo}"])
        t_a = float(np.mean([g_a[p] for p in shared]))
        t_b = float(np.mean([g_b[p] for p in shared]))
        on = f", on the {len(shared)} Garnets both hold"
    margin, text = None, ""
    if paired:
        pair = _paired(
            rs.per_garnet(fig_b, algo, hs, "mean_T"), rs.per_garnet(fig_a, algo, hs, "mean_T")
        )
        # the tests of direction here claim fig b above fig a
        margin, text = _margin(pair, f"fig {fig_b} - fig {fig_a}", 1 if test(t_a, t_b) else -1)
    return _part(
        name,
        bool(test(t_a, t_b)),
        f"{algo} mean_T {_hs(hs)}{on}: fig {fig_a} {t_a:.3g}, fig {fig_b} {t_b:.3g} ({rule})"
        + text,
        margin=margin,
    )


def _all_of(name: str, parts: Sequence[Part]) -> Part:
    """One part made of sub-parts that must all hold (untested if any is); its margin is
    ``within noise`` when any sub-part's is."""
    missing = [m for p in parts for m in p["missing"]]
    if missing:
        return _untested(name, missing)
    margins = [p["margin"] for p in parts if p["margin"] is not None]
    margin = None if not margins else ("within noise" if "within noise" in margins else "clear")
    return _part(
        name,
        all(p["holds"] for p in parts),
        "; ".join(p["numbers"] for p in parts),
        margin=margin,
    )


def _claim1_small_h(rs: _Rows, f: int) -> Part:
    name = f"fig {f}: CSI and SCIRL below each of Proj, MWAL, MMP at the smallest H_E"
    hs, missing = rs.common_h(f, IRL_ALL, "mean_T")
    if missing:
        return _untested(name, missing)
    return _below(rs, name, f, IRL_SCORE, MATCHING, at_h=hs[0])


def _claim1_catch_up(rs: _Rows, f: int) -> Part:
    name = (
        f"fig {f}: MMP and MWAL reach the performance of CSI/SCIRL at the largest H_E "
        f"(within {MATCH_TOL:.0%} of the better of the two, or below it)"
    )
    algos = ("CSI", "SCIRL", "MMP", "MWAL")
    hs, missing = rs.common_h(f, algos, "mean_T")
    if not missing and len(hs) < 2:
        missing = [f"fig {f} a second H_E shared by {', '.join(algos)}"]
    if missing:
        return _untested(name, missing)
    h0, h1 = hs[0], hs[-1]

    def best(h: int) -> float:
        return min(rs.at(f, b, h, "mean_T") for b in IRL_SCORE)

    def gap(a: str, h: int) -> float:
        return rs.at(f, a, h, "mean_T") - best(h)

    gaps = {a: (gap(a, h0), gap(a, h1)) for a in ("MMP", "MWAL")}
    text = ", ".join(f"{a} {g0:.3g} -> {g1:.3g}" for a, (g0, g1) in gaps.items())
    bar = MATCH_TOL * best(h1)
    return _part(
        name,
        all(g1 <= bar for _, g1 in gaps.values()),
        f"fig {f}, T minus best of CSI/SCIRL, H_E {h0} -> {h1}: {text} "
        f"(needs <= {bar:.3g} at H_E {h1})",
    )


def _claim1(rs: _Rows) -> list[Part]:
    parts: list[Part] = []
    for f in (6, 7):
        parts += [
            _claim1_small_h(rs, f),
            _claim1_catch_up(rs, f),
            _below(
                rs,
                f"fig {f}: every IRL algorithm (CSI, SCIRL, Proj, MWAL, MMP) below the IL "
                "ones other than RCAL (Classif, Tree) on average",
                f,
                IRL_ALL,
                ("Classif", "Tree"),
            ),
            _within(
                rs,
                f"fig {f}: RCAL within {MATCH_TOL:.0%} of CSI (equal by construction when CSI's "
                "head is J*, Theorem 2)",
                f,
                "RCAL",
                "CSI",
                MATCH_TOL,
            ),
            _below(
                rs,
                f"fig {f}: std_A of Classif, RCAL, SCIRL, Tree, CSI below MMP, MWAL, Proj",
                f,
                ("Classif", "RCAL", "SCIRL", "Tree", "CSI"),
                ("MMP", "MWAL", "Proj"),
                stat="std_A",
            ),
        ]
    return parts


def _claim2(rs: _Rows) -> list[Part]:
    return [
        _below(
            rs,
            "fig 8: SCIRL below the other IRL algorithms (CSI, Proj, MWAL, MMP)",
            8,
            ("SCIRL",),
            ("CSI", *MATCHING),
        ),
        _all_of(
            "Proj, MWAL, MMP worse in fig 8 than in fig 7",
            [
                _across(rs, a, a, 7, 8, lambda t7, t8: t8 > t7, "needs fig 8 > fig 7")
                for a in MATCHING
            ],
        ),
        _across(
            rs,
            "CSI worse in fig 8 than in fig 7",
            "CSI",
            7,
            8,
            lambda t7, t8: t8 > t7,
            "needs fig 8 > fig 7",
        ),
        _below(
            rs,
            "fig 8: RCAL (CSI's first step) below CSI: the loss is CSI's regression step",
            8,
            ("RCAL",),
            ("CSI",),
        ),
        _all_of(
            f"Tree and Classif within {UNCHANGED_TOL:.0%} of fig 7",
            [
                _across(
                    rs,
                    a,
                    a,
                    7,
                    8,
                    lambda t7, t8: abs(t8 - t7) <= UNCHANGED_TOL * t7,
                    f"needs |fig 8 - fig 7| <= {UNCHANGED_TOL:.0%} of fig 7",
                    paired=False,
                )
                for a in ("Tree", "Classif")
            ],
        ),
    ]


def _claim3(rs: _Rows) -> list[Part]:
    return [
        _below(
            rs,
            "fig 9: CSI lowest mean T among CSI, SCIRL, Proj, MWAL, MMP",
            9,
            ("CSI",),
            ("SCIRL", *MATCHING),
        ),
        _within(
            rs,
            f"fig 9: RCAL within {MATCH_TOL:.0%} of CSI (equal by construction when CSI's head "
            "is J*, Theorem 2)",
            9,
            "RCAL",
            "CSI",
            MATCH_TOL,
        ),
    ]


def _claim4(rs: _Rows) -> list[Part]:
    name = "fig 10: no IRL algorithm below both Classif and RCAL on average"
    vals, hs, missing = _averages(rs, 10, [*IRL_ALL, "Classif", "RCAL"])
    if vals is None:
        first = _untested(name, missing)
    else:
        bar = min(vals["Classif"], vals["RCAL"])
        beats = [a for a in IRL_ALL if vals[a] < bar]
        # decisive pair: the best IRL algorithm against the better of Classif and RCAL
        best = min(IRL_ALL, key=vals.__getitem__)
        il = min(("Classif", "RCAL"), key=vals.__getitem__)
        pair = _paired(rs.per_garnet(10, best, hs, "mean_T"), rs.per_garnet(10, il, hs, "mean_T"))
        margin, text = _margin(pair, f"{best} - {il}", 1 if not beats else -1)
        first = _part(
            name,
            not beats,
            f"fig 10, mean_T, {_hs(hs)}: "
            f"{_fmt({a: vals[a] for a in IRL_ALL})} vs "
            f"{_fmt({a: vals[a] for a in ('Classif', 'RCAL')})}"
            + (f"; below both: {', '.join(beats)}" if beats else "")
            + text,
            margin=margin,
        )
    return [first, _below(rs, "fig 10: CSI below Tree", 10, ("CSI",), ("Tree",))]


def _claim5(rs: _Rows) -> list[Part]:
    present = [f for f in sorted(FIGURES) if f in rs.figures] + [
        f for f in rs.figures if f not in FIGURES
    ]
    if not present:
        return [
            _untested(
                "every figure: SCIRL and CSI faster than Proj, MWAL, MMP",
                [f"figs {', '.join(map(str, sorted(FIGURES)))}"],
            )
        ]
    return [
        _below(
            rs,
            f"fig {f}: SCIRL and CSI faster than Proj, MWAL, MMP",
            f,
            IRL_SCORE,
            MATCHING,
            stat="mean_seconds",
            unit=" s",
        )
        for f in present
    ]


_CLAIMS: tuple[tuple[int, str, Callable[[_Rows], list[Part]]], ...] = (
    (
        1,
        "Setting 1 (figs 6, 7): CSI and SCIRL beat Proj/MWAL/MMP at small H_E; MMP and MWAL "
        "reach them as H_E grows; IRL beats IL except RCAL, which matches CSI; Classif, RCAL, "
        "SCIRL, Tree, CSI have low std, MMP, MWAL, Proj do not",
        _claim1,
    ),
    (
        2,
        "Setting 2 (fig 8 vs fig 7): SCIRL good against the other IRL algorithms; MMP, MWAL, "
        "Proj degrade; CSI suffers, from its regression step (RCAL, its first step, does well); "
        "Tree and Classif unchanged",
        _claim2,
    ),
    (3, "Setting 3 (fig 9): CSI best among IRL algorithms; RCAL equal to CSI", _claim3),
    (4, "Setting 4 (fig 10): no IRL algorithm beats Classif and RCAL; CSI beats Tree", _claim4),
    (5, "SCIRL and CSI cost less time than Proj, MWAL, MMP in every setting", _claim5),
)


def _verdict(parts: Sequence[Part]) -> str:
    n = len(parts)
    tested = [p for p in parts if p["holds"] is not None]
    k = sum(bool(p["holds"]) for p in tested)
    missing = list(dict.fromkeys(m for p in parts for m in p["missing"]))
    note = f"not tested (missing: {', '.join(missing)})"
    if not tested:
        return note
    noisy = [p["id"] for p in tested if p.get("margin") == "within noise"]
    noise = f"; within noise: {', '.join(noisy)}" if noisy else ""
    if k == n:
        return "supported" + noise
    head = "contradicted" if k == 0 else "partly supported"
    head += f" ({k}/{n} parts)"
    return (head if len(tested) == n else f"{head}; {n - len(tested)}/{n} parts {note}") + noise


def _result(part: Part) -> str:
    result = {True: "holds", False: "fails", None: "not tested"}[part["holds"]]
    return result + (" (within noise)" if part.get("margin") == "within noise" else "")


def _body(part: Part) -> str:
    return part["numbers"] or f"missing: {', '.join(part['missing'])}"


def _tagged(part: Part) -> str:
    return f"[{part['id']} {_result(part)}] {_body(part)}"


def check_claims(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The five claims of SPEC section 8, each tested by explicit rules on the summary rows.

    Every comparison "on average" uses a row's ``mean_T`` (or ``std_A``, ``mean_seconds``)
    averaged over the H_E values that all the algorithms compared share in that figure; "A below
    B" for groups means every member of A strictly below every member of B (max A < min B).

    Claim 1, setting 1, tested separately in fig 6 and fig 7 (5 parts each, 10 in all):
      (a) at the smallest shared H_E, max(T_CSI, T_SCIRL) < min(T_Proj, T_MWAL, T_MMP);
      (b) "when the number of expert data grows, MMP and MWAL manage to obtain the same
          performance as CSI and SCIRL": at the largest shared H_E, T_X - min(T_CSI, T_SCIRL)
          <= MATCH_TOL * min(T_CSI, T_SCIRL) for X = MMP and MWAL (needs two H_E values; the
          gaps at the smallest H_E are printed too);
      (c) "IRL algorithms outperform IL algorithms at the exception of RCAL": every one of CSI,
          SCIRL, Proj, MWAL, MMP below Classif and Tree on average;
      (d) |T_RCAL - T_CSI| <= MATCH_TOL * T_CSI on average (with CSI's exact J* head the two
          policies are the same by construction: a check of the implementation);
      (e) std_A of Classif, RCAL, SCIRL, Tree, CSI below that of MMP, MWAL, Proj on average.
    Claim 2, fig 8 against fig 7, each algorithm averaged over the H_E both figures share:
      (a) "SCIRL manages to obtain good results ... compared with the other IRL algorithms":
          SCIRL below each of CSI, Proj, MWAL, MMP in fig 8;
      (b) T_X(8) > T_X(7) for each of Proj, MWAL, MMP;
      (c) "CSI suffers": T_CSI(8) > T_CSI(7);
      (d) "RCAL that is used as the first step of CSI performs well, and thus the bad
          performance of CSI comes from the regression step": RCAL below CSI in fig 8;
      (e) |T_X(8) - T_X(7)| <= UNCHANGED_TOL * T_X(7) for Tree and Classif.
    Claim 3, fig 9: (a) CSI below each of SCIRL, Proj, MWAL, MMP; (b) RCAL within MATCH_TOL of
      CSI as in 1(d).
    Claim 4, fig 10: (a) no IRL algorithm (CSI, SCIRL, Proj, MWAL, MMP) below min(T_Classif,
      T_RCAL); (b) CSI below Tree. ("CSI beats Classif once L_NE grows" needs an L_NE sweep,
      which the records do not hold: not tested.)
    Claim 5, one part per figure present (6-10): max(seconds of SCIRL, CSI) < min(seconds of
      Proj, MWAL, MMP), mean_seconds averaged over H_E; not tested when no figure is present.

    Noise: a part that compares means in one direction (1.1, 1.3, 1.5, 1.6, 1.8, 1.10, 2.1-2.4,
    3.1, 4.1, 4.2, claim 5) also gets paired differences per Garnet, over the Garnets both
    sides hold, with a 95% percentile bootstrap interval over Garnets (a fixed seed): for a
    group comparison that holds, every (lower, upper) pair, the least clear reported; when it
    fails, the failing pair (the highest of the lower group against the lowest of the upper);
    for 2.2-2.3 the algorithm in fig 8 against itself in fig 7. Its ``margin`` is "clear" when
    the interval lies on the side of the verdict and "within noise" when it does not (it
    contains 0, or the shared Garnets point the other way). The verdict is computed from the
    means as below; the parts within noise are listed after it ("; within noise: 2.1, 2.2").
    Rows without per-Garnet values (read back from a CSV) get no margin. For 4.1 the decisive
    pair is the best IRL algorithm against the better of Classif and RCAL. The tolerance parts
    (1.2, 1.4, 1.7, 1.9, 2.5, 3.2) have none.

    A part whose figure, algorithms or H_E values are absent is untested, listing what is
    missing. Verdict of a claim with n parts, k of which hold: "supported" iff k = n;
    "contradicted (0/n parts)" when none of the tested parts holds; "partly supported (k/n
    parts)" otherwise; untested parts append "; j/n parts not tested (missing: ...)"; a claim
    with no tested part is "not tested (missing: ...)".

    Returns one dict per claim: ``id``, ``claim``, ``numbers`` (the parts' numbers, "; "-joined,
    each tagged with its part id and holds / fails / not tested), ``verdict`` and ``parts``
    (``id`` such as "1.3", ``part``: what it tests, ``holds``: True / False / None,
    ``numbers``, ``missing``).
    """
    rs = _Rows(rows)
    claims = []
    for cid, text, rule in _CLAIMS:
        parts = [{"id": f"{cid}.{j}", **p} for j, p in enumerate(rule(rs), 1)]
        claims.append(
            {
                "id": cid,
                "claim": text,
                "numbers": "; ".join(_tagged(p) for p in parts),
                "verdict": _verdict(parts),
                "parts": parts,
            }
        )
    return claims


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def write_claims_md(
    claims: Sequence[dict[str, Any]],
    path: PathLike,
    covered: dict[int, tuple[int, int, int]] | None = None,
) -> Path:
    """``claims`` as a markdown table (claim | numbers | verdict) then one table of parts,
    written atomically; ``covered`` (from :func:`coverage`) adds what each figure rests on."""
    lines = [
        "# The paper's claims (SPEC section 8) against these results",
        "",
        "Verdicts are computed by `lfd_torch.experiments.aggregate.check_claims` from the "
        "records, with the rules and thresholds in its docstring (the thresholds are this "
        "project's choices: the paper states its claims in words); never edit them by hand "
        "(rerun `write_all`). A comparison whose paired 95% Garnet-bootstrap interval "
        "contains 0 is marked *within noise*.",
        "",
    ]
    if covered:
        lines.append(
            "Records: "
            + "; ".join(
                f"fig {f}: {p} Garnets x {q} data sets ({n} runs)"
                for f, (p, q, n) in covered.items()
            )
            + "."
        )
        lines.append("")
    lines += [
        "| claim | numbers | verdict |",
        "| --- | --- | --- |",
    ]
    for c in claims:
        numbers = "<br>".join(_cell(_tagged(p)) for p in c["parts"])
        lines.append(f"| {c['id']}. {_cell(c['claim'])} | {numbers} | {_cell(c['verdict'])} |")
    lines += [
        "",
        "## Parts",
        "",
        "| part | test | result | numbers |",
        "| --- | --- | --- | --- |",
    ]
    for c in claims:
        for p in c["parts"]:
            lines.append(f"| {p['id']} | {_cell(p['part'])} | {_result(p)} | {_cell(_body(p))} |")
    return atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
