"""From ``results.jsonl`` to the paper's tables, figures and claims (Section V, SPEC section 8).

``load_records`` reads the runner's JSON lines; ``summarize`` reduces them to one row per
(figure, algorithm, H_E) with the paper's statistics (SPEC section 6: the mean of ``T^{p,q}`` over
all (p, q) and ``std_A``, the mean over Garnets of the std over data sets) plus a Garnet bootstrap
interval; ``plot_figure`` draws a figure's two panels (performance, standard deviation);
``write_report`` writes them with ``claims.md`` (the claims are
:mod:`lfd_torch.experiments.claims`, re-exported here).
"""

from __future__ import annotations

import csv
import io
import json
import os
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lfd_torch.atomic import atomic_write_bytes
from lfd_torch.evaluation import per_garnet_stats
from lfd_torch.experiments.claims import (
    IRL_ALL,
    MATCH_TOL,
    UNCHANGED_TOL,
    _finite,
    check_claims,
    write_claims_md,
)
from lfd_torch.experiments.figures import ALGORITHMS, FIGURES

__all__ = [
    "SUMMARY_COLUMNS",
    "TRANSFER_STATS",
    "TRANSFER_COLUMNS",
    "BOOTSTRAP_SAMPLES",
    "MATCH_TOL",
    "UNCHANGED_TOL",
    "IRL_ALL",
    "load_records",
    "records_file",
    "summarize",
    "write_summary_csv",
    "plot_figure",
    "check_claims",
    "write_claims_md",
    "write_all",
    "write_report",
]

PathLike = str | os.PathLike[str]

REQUIRED_KEYS = ("figure", "algo", "H_E", "garnet", "dataset", "T")
SUMMARY_COLUMNS: tuple[str, ...] = (
    "figure",
    "setting",
    "d",
    "algo",
    "H_E",
    "n_garnets",
    "n_datasets",
    "n_runs",
    "n_nonfinite",
    "mean_T",
    "std_A",
    "ci_low",
    "ci_high",
    "mean_seconds",
    "mean_T_policy",
    "mean_T_mixture",
)

# the transfer scores of a --figure transfer sweep (docs/spec.md section 9) and their columns,
# written only when the records carry them (other summaries keep their columns)
TRANSFER_STATS: tuple[str, ...] = ("T_transfer", "T_gamma")
TRANSFER_COLUMNS: tuple[str, ...] = (
    "mean_T_transfer",
    "ci_low_T_transfer",
    "ci_high_T_transfer",
    "mean_T_gamma",
    "ci_low_T_gamma",
    "ci_high_T_gamma",
)

BOOTSTRAP_SAMPLES = 2000
"""Resamples of the Garnets behind ``ci_low`` / ``ci_high``."""
CI_LEVEL = 0.95

_MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*", "h", "<", ">")
# the lines beyond the nine algorithms (CSI+PRIOR, ...): colours outside matplotlib's ten
_EXTRA_COLOURS = ("black", "darkgoldenrod", "teal", "crimson", "indigo", "olivedrab")


# ----------------------------------------------------------------------------------------- input


def records_file(folder: PathLike, name: str = "results.jsonl") -> Path:
    """A sweep folder's records: ``name`` where it exists, else its gzipped ``name.gz`` (a
    committed folder keeps them gzipped) where that exists, else ``name`` (to report missing)."""
    path = Path(folder) / name
    gz = path.with_name(name + ".gz")
    return gz if not path.exists() and gz.exists() else path


def load_records(path: PathLike) -> list[dict[str, Any]]:
    """The records of a ``results.jsonl`` file (or a gzipped ``results.jsonl.gz``), one JSON
    object a line, in file order.

    Blank lines are skipped. A last line that does not parse is a write cut short by a kill and is
    ignored (with a warning); any other corrupt line, a line that is not a JSON object, or one
    lacking a key of ``REQUIRED_KEYS`` raises ``ValueError`` naming its line number.
    """
    path = Path(path)
    if path.suffix == ".gz":
        import gzip
        import zlib

        try:
            lines = gzip.decompress(path.read_bytes()).decode().split("\n")
        except (EOFError, OSError, zlib.error, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: not a whole gzipped records file ({err})") from None
    else:
        lines = path.read_text().split("\n")
    last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    records: list[dict[str, Any]] = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as err:
            if i == last:
                warnings.warn(
                    f"{path}:{i + 1}: ignoring a truncated last line (a killed writer)",
                    stacklevel=2,
                )
                continue
            raise ValueError(
                f"{path}:{i + 1}: corrupt record ({err.msg}); fix or delete that line"
            ) from None
        if not isinstance(rec, dict):
            raise ValueError(f"{path}:{i + 1}: expected a JSON object, got {type(rec).__name__}")
        missing = [k for k in REQUIRED_KEYS if k not in rec]
        if missing:
            raise ValueError(f"{path}:{i + 1}: record lacks {', '.join(missing)}")
        wrong = [k for k in ("figure", "H_E", "garnet", "dataset") if not _integer(rec[k])]
        if not isinstance(rec["algo"], str):
            wrong.append("algo")
        if rec["T"] is not None and not (
            isinstance(rec["T"], int | float) and not isinstance(rec["T"], bool)
        ):
            wrong.append("T")
        if wrong:
            raise ValueError(
                f"{path}:{i + 1}: the record's {', '.join(wrong)} must be integers (algo a "
                "name, T a number or null)"
            )
        records.append(rec)
    return records


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# ----------------------------------------------------------------------------------- statistics


def _mean(values: Iterable[Any]) -> float | None:
    vals = [v for v in (_finite(x) for x in values) if v is not None]
    return float(np.mean(vals)) if vals else None


def _algo_order(name: str) -> tuple[int, str]:
    return (ALGORITHMS.index(name), "") if name in ALGORITHMS else (len(ALGORITHMS), name)


def _single(values: set[Any], default: Any, what: str) -> Any:
    values.discard(None)
    if len(values) == 1:
        return next(iter(values))
    if len(values) > 1:
        warnings.warn(
            f"records disagree on {what}: {sorted(values)}; using {default}", stacklevel=3
        )
    return default


def _bootstrap_ci(
    sums: np.ndarray, counts: np.ndarray, rng: np.random.Generator
) -> tuple[float, float]:
    """Percentile interval of the pooled mean, resampling Garnets with replacement.

    A resample of Garnets ``p_1..p_n`` has mean ``sum_i S_{p_i} / sum_i n_{p_i}`` (S: the sum of
    a Garnet's T, n: its number of data sets), i.e. the mean of the per-Garnet means when every
    Garnet has as many data sets, and the statistic ``mean_T`` itself on ragged data.
    """
    idx = rng.integers(0, len(sums), size=(BOOTSTRAP_SAMPLES, len(sums)))
    stats = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)
    alpha = (1.0 - CI_LEVEL) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(low), float(high)


def summarize(records: Sequence[dict[str, Any]], *, seed: int = 0) -> list[dict[str, Any]]:
    """One row per (figure, algo, H_E) with the columns of ``SUMMARY_COLUMNS``.

    - A record repeated for the same (figure, algo, H_E, garnet, dataset) counts once: the last
      one wins (a resumed run that re-wrote a unit).
    - Records whose ``T`` is null, NaN or infinite are left out of every statistic and counted in
      ``n_nonfinite``; a group with no finite ``T`` keeps its row with empty statistics.
    - Ragged data (Garnets with different numbers of data sets) is handled per Garnet, with no
      padding: ``per_garnet_stats`` of each Garnet's row gives its mean and std (ddof=0, 0 for a
      single data set); ``std_A`` is the mean of those stds over Garnets and ``mean_T`` the mean
      over all (p, q) pooled. On rectangular data this is exactly ``per_garnet_stats(T[p, q])``.
    - ``n_datasets`` is the largest number of data sets of one Garnet; ``n_runs`` the number of
      finite records used.
    - ``ci_low``/``ci_high``: a 95% percentile bootstrap of ``mean_T`` over Garnets (B =
      ``BOOTSTRAP_SAMPLES``), with a fresh ``numpy.random.default_rng(seed)`` for every row, so a
      row's interval depends on its own data and ``seed`` only, not on the other rows. It
      collapses to a point when all Garnets have the same mean (or there is one Garnet).
    - ``mean_seconds``, ``mean_T_policy``, ``mean_T_mixture``: means over the finite values
      present, ``None`` (an empty CSV cell) when there are none.
    - ``per_garnet`` (not a CSV column): ``{"mean_T" | "std_A" | "mean_seconds": {garnet:
      value}}``, the per-Garnet values behind the paired intervals of :func:`check_claims`
      (and ``"T_transfer"`` / ``"T_gamma"`` in a transfer sweep's rows).
    - ``mean_T_transfer``, ``ci_low_T_transfer``, ``ci_high_T_transfer`` and the same for
      ``T_gamma``: the transfer scores' means and Garnet-bootstrap intervals, when the records
      carry them (``TRANSFER_STATS``).
    """
    groups: dict[tuple[int, str, int], dict[tuple[int, int], dict[str, Any]]] = {}
    for i, rec in enumerate(records):
        missing = [k for k in REQUIRED_KEYS if k not in rec]
        if missing:
            raise ValueError(f"record {i} lacks {', '.join(missing)}")
        key = (int(rec["figure"]), str(rec["algo"]), int(rec["H_E"]))
        groups.setdefault(key, {})[(int(rec["garnet"]), int(rec["dataset"]))] = rec

    rows: list[dict[str, Any]] = []
    for key in sorted(groups, key=lambda k: (k[0], _algo_order(k[1]), k[2])):
        figure, algo, h_e = key
        recs = list(groups[key].values())
        spec = FIGURES.get(figure)
        per_garnet: dict[int, list[float]] = {}
        seconds: dict[int, list[float]] = {}
        n_nonfinite = 0
        for (garnet, _), rec in sorted(groups[key].items()):
            t = _finite(rec["T"])
            if t is None:
                n_nonfinite += 1
            else:
                per_garnet.setdefault(garnet, []).append(t)
            sec = _finite(rec.get("seconds"))
            if sec is not None:
                seconds.setdefault(garnet, []).append(sec)
        row: dict[str, Any] = {
            "figure": figure,
            "setting": _single(
                {r.get("setting") for r in recs}, spec.setting if spec else None, "setting"
            ),
            "d": _single({r.get("d") for r in recs}, spec.d if spec else None, "d"),
            "algo": algo,
            "H_E": h_e,
            "n_garnets": len(per_garnet),
            "n_datasets": max((len(v) for v in per_garnet.values()), default=0),
            "n_runs": sum(len(v) for v in per_garnet.values()),
            "n_nonfinite": n_nonfinite,
            "mean_T": None,
            "std_A": None,
            "ci_low": None,
            "ci_high": None,
        }
        # (mean, std) of each Garnet: std_A averages the stds; check_claims pairs them (and the
        # means) Garnet by Garnet
        stats = {p: per_garnet_stats(np.asarray(v)[None, :]) for p, v in per_garnet.items()}
        if per_garnet:
            sums = np.array([sum(v) for v in per_garnet.values()])
            counts = np.array([len(v) for v in per_garnet.values()], dtype=np.float64)
            row["mean_T"] = float(sums.sum() / counts.sum())
            row["std_A"] = float(np.mean([s for _, s in stats.values()]))
            row["ci_low"], row["ci_high"] = _bootstrap_ci(sums, counts, np.random.default_rng(seed))
        row["per_garnet"] = {  # not a CSV column
            "mean_T": {p: m for p, (m, _) in stats.items()},
            "std_A": {p: s for p, (_, s) in stats.items()},
            "mean_seconds": {p: float(np.mean(v)) for p, v in seconds.items()},
        }
        for stat in TRANSFER_STATS:  # T' of a transfer sweep: its mean, interval, per Garnet
            scores: dict[int, list[float]] = {}
            for (garnet, _), rec in sorted(groups[key].items()):
                v = _finite(rec.get(stat))
                if v is not None:
                    scores.setdefault(garnet, []).append(v)
            if scores:
                sums = np.array([sum(v) for v in scores.values()])
                counts = np.array([len(v) for v in scores.values()], dtype=np.float64)
                row[f"mean_{stat}"] = float(sums.sum() / counts.sum())
                row[f"ci_low_{stat}"], row[f"ci_high_{stat}"] = _bootstrap_ci(
                    sums, counts, np.random.default_rng(seed)
                )
                row["per_garnet"][stat] = {p: float(np.mean(v)) for p, v in scores.items()}
        row["mean_seconds"] = _mean(r.get("seconds") for r in recs)
        row["mean_T_policy"] = _mean(r.get("T_policy") for r in recs)
        row["mean_T_mixture"] = _mean(r.get("T_mixture") for r in recs)
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------- output


def _atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:mod:`lfd_torch.atomic`)."""
    return atomic_write_bytes(path, data)


def write_summary_csv(rows: Sequence[dict[str, Any]], path: PathLike) -> Path:
    """``rows`` as CSV with the columns of ``SUMMARY_COLUMNS`` in that order, then
    ``TRANSFER_COLUMNS`` when a row has a transfer score (None: empty cell; floats at full
    precision), written atomically."""
    columns = SUMMARY_COLUMNS
    if any(row.get(c) is not None for row in rows for c in TRANSFER_COLUMNS):
        columns += TRANSFER_COLUMNS
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if row.get(c) is None else row[c] for c in columns])
    return _atomic_write_bytes(path, buf.getvalue().encode())


def _figure_title(rows: Sequence[dict[str, Any]], figure: int) -> str:
    spec = FIGURES.get(figure)
    setting = next((r["setting"] for r in rows if r.get("setting") is not None), None)
    d = next((r["d"] for r in rows if r.get("d") is not None), None)
    setting = spec.setting if setting is None and spec else setting
    d = spec.d if d is None and spec else d
    n_p = max((int(r.get("n_garnets") or 0) for r in rows), default=0)
    n_q = max((int(r.get("n_datasets") or 0) for r in rows), default=0)
    size = f", {n_p} Garnets x {n_q} data sets" if n_p else ""
    return f"Fig. {figure} (setting {setting}, d={d}{size})"


def coverage(rows: Sequence[dict[str, Any]]) -> dict[int, tuple[int, int, int]]:
    """Per figure of the summary: (Garnets, data sets per Garnet, learner runs), the most
    of any (algorithm, H_E) row (a partial sweep has fewer Garnets than its preset)."""
    out: dict[int, tuple[int, int, int]] = {}
    for r in rows:
        f = int(r["figure"])
        p, q, n = (int(r.get(k) or 0) for k in ("n_garnets", "n_datasets", "n_runs"))
        old = out.get(f, (0, 0, 0))
        out[f] = (max(old[0], p), max(old[1], q), old[2] + n)
    return dict(sorted(out.items()))


def line_style(algo: str, algos: Sequence[str]) -> dict[str, str]:
    """The colour, marker and line style of ``algo`` in every figure: an algorithm by its place
    in ``ALGORITHMS`` (matplotlib's ten colours, solid); an extra line by its place among the
    extra lines of ``algos`` (colours of their own, dashed), so that no two lines of a plot
    with up to six extra lines share a colour."""
    extras = [a for a in algos if a not in ALGORITHMS]
    if algo in ALGORITHMS:
        k = ALGORITHMS.index(algo)
        return {"color": f"C{k % 10}", "marker": _MARKERS[k % len(_MARKERS)], "linestyle": "-"}
    j = extras.index(algo)
    return {
        "color": _EXTRA_COLOURS[j % len(_EXTRA_COLOURS)],
        "marker": _MARKERS[(len(ALGORITHMS) + j) % len(_MARKERS)],
        "linestyle": "--",
    }


def h_axis(ax: Any, h_all: Sequence[int], ylabel: str, title: str, fontsize: int) -> None:
    """A panel against H_E: log scale with a tick at each H_E of the grid, from 0 up."""
    ax.set_xscale("log")
    ax.set_xticks(h_all, labels=[str(h) for h in h_all])
    ax.set_xticks([], minor=True)
    ax.set_xlabel("H_E (expert trajectory length)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=fontsize)
    ax.grid(True, alpha=0.3)
    ax.set_ylim(bottom=0)


def plot_figure(rows: Sequence[dict[str, Any]], figure: int, path: PathLike) -> Path:
    """Figure ``figure`` as the paper draws it: (a) mean T against H_E with its bootstrap band,
    (b) std_A against H_E, one line per algorithm, log-scale H_E; a PNG written atomically.

    Colours and markers follow the algorithm's place in ``ALGORITHMS``, so an algorithm looks the
    same in every figure. Raises ``ValueError`` when ``rows`` holds nothing for ``figure``.
    """
    from matplotlib.figure import Figure  # no pyplot: no display, no global state

    mine = [r for r in rows if r["figure"] == figure and r.get("mean_T") is not None]
    if not mine:
        have = sorted({r["figure"] for r in rows})
        raise ValueError(f"no rows with a finite mean T for figure {figure}; rows hold {have}")
    title = _figure_title(mine, figure)
    fig = Figure(figsize=(11, 4), dpi=100, layout="constrained")
    ax_t, ax_s = fig.subplots(1, 2)
    algos = sorted({r["algo"] for r in mine}, key=_algo_order)
    h_all = sorted({r["H_E"] for r in mine})
    for algo in algos:
        pts = sorted((r for r in mine if r["algo"] == algo), key=lambda r: r["H_E"])
        style = {**line_style(algo, algos), "ms": 5}
        h = [r["H_E"] for r in pts]
        ax_t.plot(h, [r["mean_T"] for r in pts], label=algo, **style)
        ax_t.fill_between(
            h,
            [r["ci_low"] for r in pts],
            [r["ci_high"] for r in pts],
            color=style["color"],
            alpha=0.12,
            linewidth=0,
        )
        ax_s.plot(h, [r["std_A"] for r in pts], label=algo, **style)
    fig.suptitle(title, fontsize=11)
    for ax, panel, ylabel in (
        (ax_t, "(a) performance", "T (normalized error)"),
        (ax_s, "(b) standard deviation", "std_A"),
    ):
        h_axis(ax, h_all, ylabel, panel, fontsize=10)
    ax_s.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return _atomic_write_bytes(path, buf.getvalue())


def write_all(records_path: PathLike, out_dir: PathLike, *, seed: int = 0) -> dict[str, Path]:
    """Load ``records_path`` and :func:`write_report` its records into ``out_dir``."""
    return write_report(load_records(records_path), out_dir, seed=seed)


def write_report(
    records: Sequence[dict[str, Any]], out_dir: PathLike, *, seed: int = 0
) -> dict[str, Path]:
    """Write ``summary.csv``, ``fig{N}.png`` for every figure present, ``claims.md`` and the
    ``tensorboard/`` runs of ``records`` into ``out_dir`` (created if needed), and for records of
    a transfer sweep ``transfer.png`` and ``transfer.md``
    (:mod:`lfd_torch.experiments.transfer`). Returns their paths: keys ``summary``, ``claims``,
    ``fig{N}``, ``tensorboard``, ``transfer_plot`` and ``transfer``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = summarize(records, seed=seed)
    paths = {"summary": write_summary_csv(rows, out / "summary.csv")}
    for f in sorted({r["figure"] for r in rows if r.get("mean_T") is not None}):
        paths[f"fig{f}"] = plot_figure(rows, f, out / f"fig{f}.png")
    paths["claims"] = write_claims_md(check_claims(rows), out / "claims.md", coverage(rows))
    if any(r.get("mean_T_transfer") is not None for r in rows):  # a transfer sweep
        from lfd_torch.experiments.transfer import plot_transfer, write_transfer_md

        paths["transfer_plot"] = plot_transfer(rows, out / "transfer.png")
        paths["transfer"] = write_transfer_md(rows, out / "transfer.md")
    from lfd_torch.experiments.tensorboard import write_tensorboard

    paths["tensorboard"] = write_tensorboard(rows, out / "tensorboard")
    return paths
