"""Run a sweep: units of work, local process pool or Ray, results that survive a kill.

One unit is (figure, Garnet p, data set q): it builds and solves Garnet p once, then for every
H_E of the grid samples (D_E, D_NE) and runs every algorithm on them. Its records (one per
algorithm x H_E) are appended to ``results.jsonl`` in a single write when the unit ends, so a
killed sweep loses at most the units in flight; a rerun with the same arguments skips the units
already there (and drops a unit whose records a kill cut short).

A sweep holds an exclusive lock on its directory (``OUT/.lock``, with its pid in it) while it
runs: a second sweep into the same directory is refused (:class:`SweepLocked`) before it writes
anything. Its arguments are checked in the parent before any file is written
(:func:`check_sweep`, the budget :data:`LIMITS`), pool workers die with the parent (a killed
sweep leaves no worker running), and a record is appended whole or not at all.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import os
import signal
import sys
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from lfd_torch.atomic import atomic_write_text, write_all
from lfd_torch.experiments.figures import (
    FIGURES,
    TRANSFER_GAMMA,
    TRANSFER_SEED_OFFSET,
    Sweep,
    algorithm_overrides,
    resolved_boost_depth,
)

__all__ = [
    "Unit",
    "units_of",
    "run_unit",
    "unit_config",
    "ResultStore",
    "run_sweep",
    "SweepMismatch",
    "SweepLocked",
    "CorruptResults",
    "LIMITS",
    "check_sweep",
    "check_workers",
    "sweep_lock",
    "LogProgress",
]

RESULTS = "results.jsonl"
SWEEP_FILE = "sweep.json"
LOCK_FILE = ".lock"

try:
    import fcntl
except ImportError:  # not POSIX: no directory lock
    fcntl = None  # type: ignore[assignment]

LIMITS: dict[str, int] = {
    # transitions of one data set: L_E x max(H_E) expert ones, L_NE x H_NE uniform ones (each)
    "transitions": 10**7,
    # units of a sweep: figures x n_garnets x n_datasets
    "units": 10**7,
    # values of the H_E grid
    "h_grid": 100,
    # steps, boost_steps and solver_iterations (each)
    "iterations": 10**6,
    "boost_depth": 64,
    "workers": 1024,
    "seed": 2**63 - 1,
}
"""The budget a sweep's arguments must stay within (:func:`check_sweep`): far above the
paper's protocol (1,000 transitions a data set, 5,000 units, 300 steps), low enough that a typo
(``--l-ne 1000000000``) is an error at once instead of a worker that runs out of memory."""


def _integer(name: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    if value > high:  # type: ignore[operator]  # typeshed's numbers.Real has no __gt__
        raise ValueError(f"{name} must be <= {high} (the budget runner.LIMITS), got {value}")
    return int(value)


def check_sweep(sweep: Sweep) -> Sweep:
    """``sweep`` if every argument is usable, else ``ValueError`` with one line saying which:
    finite numbers, ``gamma`` in [0, 1), counts >= 1, sizes within :data:`LIMITS`, known
    figures and algorithms, no value twice. Runs in the parent before any file is written (the
    workers would find the same faults one unit at a time, after ``sweep.json`` is written)."""
    gamma = sweep.gamma
    if isinstance(gamma, bool) or not isinstance(gamma, numbers.Real):
        raise ValueError(f"--gamma must be a number, got {gamma!r}")
    if not math.isfinite(gamma) or not 0.0 <= gamma < 1.0:
        raise ValueError(f"--gamma must be a finite number in [0, 1), got {gamma}")
    top = LIMITS["iterations"]
    for name, value, low, high in (
        ("--n-garnets", sweep.n_garnets, 1, LIMITS["units"]),
        ("--n-datasets", sweep.n_datasets, 1, LIMITS["units"]),
        ("--l-e", sweep.l_e, 1, LIMITS["transitions"]),
        ("--l-ne", sweep.l_ne, 1, LIMITS["transitions"]),
        ("--h-ne", sweep.h_ne, 1, LIMITS["transitions"]),
        ("--steps", sweep.steps, 1, top),
        ("--boost-steps", sweep.boost_steps, 1, top),
        ("--solver-iterations", sweep.solver_iterations, 1, top),
        ("--seed", sweep.seed, 0, LIMITS["seed"]),
    ):
        _integer(name, value, low, high)
    if sweep.boost_depth != "auto":
        _integer("--boost-depth", sweep.boost_depth, 1, LIMITS["boost_depth"])
    grid = tuple(sweep.h_grid)
    if not grid:
        raise ValueError("--h-grid needs at least one H_E value")
    if len(grid) > LIMITS["h_grid"]:
        raise ValueError(f"--h-grid has {len(grid)} values, over the budget of {LIMITS['h_grid']}")
    for h in grid:
        _integer("every H_E of --h-grid", h, 2, LIMITS["transitions"])
    for name, values in (("--figure", sweep.figures), ("--algorithms", sweep.algorithms)):
        if not values:
            raise ValueError(f"{name} names nothing")
    for name, values in (
        ("--figure", sweep.figures),
        ("--algorithms", sweep.algorithms),
        ("--h-grid", grid),
    ):
        twice = sorted({v for v in values if list(values).count(v) > 1}, key=str)
        if twice:
            raise ValueError(f"{name} names {', '.join(map(str, twice))} more than once")
    for name, size in (
        ("L_E x max(H_E)", sweep.l_e * max(grid)),
        ("L_NE x H_NE", sweep.l_ne * sweep.h_ne),
    ):
        if size > LIMITS["transitions"]:
            raise ValueError(
                f"{name} = {size} transitions a data set, over the budget of "
                f"{LIMITS['transitions']} (runner.LIMITS)"
            )
    sweep.validate()  # known figures and algorithms, H_E >= 2
    units = len(sweep.figures) * sweep.n_garnets * sweep.n_datasets
    if units > LIMITS["units"]:
        raise ValueError(
            f"figures x n_garnets x n_datasets = {units} units, over the budget of "
            f"{LIMITS['units']} (runner.LIMITS)"
        )
    return sweep


def check_workers(workers: int | None) -> int | None:
    """``workers`` if None (the cores) or an integer in [1, LIMITS['workers']], else
    ``ValueError``."""
    if workers is not None:
        _integer("--workers", workers, 1, LIMITS["workers"])
    return workers


@dataclass(frozen=True, order=True)
class Unit:
    figure: int
    garnet: int
    dataset: int

    @property
    def key(self) -> tuple[int, int, int]:
        return (self.figure, self.garnet, self.dataset)


# the order figures run in: the d=2 figures first, the model-free ones (8, 10) after the others,
# figure 6 (d=3) last; learner seconds per unit in the paper run: 7 5.9 s, 9 4.5 s, 8 6.7 s,
# 10 8.4 s, 6 about 20 s. An interrupted long sweep holds whole figures
RUN_ORDER = (7, 9, 8, 10, 6)


def units_of(sweep: Sweep) -> list[Unit]:
    """Every unit of ``sweep`` in run order: figure by figure (:data:`RUN_ORDER`), then Garnet
    by Garnet, so the units done at any time cover whole figures and whole Garnets (up to the
    units in flight). A transfer sweep compares its settings Garnet by Garnet: it runs Garnet by
    Garnet, each Garnet's figures one after the other, so the units done cover the same Garnets
    in every figure (up to the last Garnet and the units in flight)."""
    figures = sorted(sweep.figures, key=lambda f: (RUN_ORDER + (f,)).index(f))
    if sweep.transfer:
        return [
            Unit(f, p, q)
            for p in range(sweep.n_garnets)
            for f in figures
            for q in range(sweep.n_datasets)
        ]
    return [
        Unit(f, p, q)
        for f in figures
        for p in range(sweep.n_garnets)
        for q in range(sweep.n_datasets)
    ]


def transfer_seed(garnet: int) -> int:
    """The seed of the Garnet whose successors are Garnet ``garnet``'s transfer target
    (docs/spec.md section 9: ``s' = s + 10,000``, outside the sweeps' Garnets 0-99 and the
    held-out Garnets 1000-1003 and 9000-9307 of the diagnostics)."""
    return garnet + TRANSFER_SEED_OFFSET


def data_seed(sweep: Sweep, unit: Unit, h_e: int) -> int:
    """A stable seed per (figure, Garnet, data set, H_E): the same data whatever runs it.

    With ``sweep.shared_data`` the figure is replaced by its Garnet size d, so the figures of
    one d (7-10) draw the same data sets on a Garnet and differ only in what the learners are
    told (model, basis): paired comparisons across settings without the sampling noise.
    """
    where = f"d{FIGURES[unit.figure].d}" if sweep.shared_data else str(unit.figure)
    blob = f"{sweep.seed}/{where}/{unit.garnet}/{unit.dataset}/{h_e}".encode()
    return zlib.crc32(blob)


def unit_data(sweep: Sweep, unit: Unit, garnet: Any, h_e: int) -> tuple[Any, Any]:
    """The data set ``(D_E, D_NE)`` of ``unit`` at ``H_E = h_e`` on its Garnet: expert
    trajectories, then uniform-policy ones, from the generator seeded by :func:`data_seed`."""
    from lfd_torch.data import sample_mdp, uniform_policy

    rng = np.random.default_rng(data_seed(sweep, unit, h_e))
    d_e = sample_mdp(
        garnet.mdp, garnet.expert_policy, n_trajectories=sweep.l_e, horizon=h_e, rng=rng
    )
    uniform = uniform_policy(garnet.n_states, garnet.n_actions)
    d_ne = sample_mdp(garnet.mdp, uniform, n_trajectories=sweep.l_ne, horizon=sweep.h_ne, rng=rng)
    return d_e, d_ne


def unit_config(sweep: Sweep, unit: Unit, name: str, h_e: int) -> Any:
    """The :class:`~lfd_torch.train.TrainConfig` of algorithm ``name`` in ``unit`` at
    ``H_E = h_e``: the figure's setting, the sweep's optimisation settings, the data seed."""
    from lfd_torch.train import TrainConfig

    fig = FIGURES[unit.figure]
    overrides = algorithm_overrides(name, fig)
    boosted = overrides.get("score") == "boosted"
    return TrainConfig(
        n_dims=fig.d,
        garnet_seed=unit.garnet,
        gamma=sweep.gamma,
        seed=data_seed(sweep, unit, h_e) % 2**31,
        steps=sweep.boost_steps if boosted else sweep.steps,
        boost_depth=resolved_boost_depth(sweep, fig),
        no_progress=True,
        expert_trajectories=sweep.l_e,
        expert_horizon=h_e,
        nonexpert_trajectories=sweep.l_ne,
        nonexpert_horizon=sweep.h_ne,
        solver_iterations=sweep.solver_iterations,
        **overrides,
    )


def run_unit(sweep: Sweep, unit: Unit, config_hash: str, threads: int = 1) -> list[dict[str, Any]]:
    """Every algorithm and H_E of ``sweep`` on Garnet ``unit.garnet``, data set ``unit.dataset``."""
    import torch

    from lfd_torch.envs import make_garnet
    from lfd_torch.train import Evaluator, fit_problems, garnet_problem

    torch.set_num_threads(threads)
    fig = FIGURES[unit.figure]
    # the Garnet depends on (figure's d, p) only: figures 7-10 share their d=2 Garnets
    garnet = make_garnet(fig.d, gamma=sweep.gamma, seed=unit.garnet)
    evaluator = Evaluator(garnet.mdp)
    # the changed Garnets the outputs are also scored on (sweep.transfer), by record key
    targets: dict[str, Any] = {}
    if sweep.transfer:
        targets = {
            "T_transfer": Evaluator(garnet.transferred(seed=transfer_seed(unit.garnet)).mdp),
            "T_gamma": Evaluator(garnet.transferred(gamma=TRANSFER_GAMMA).mdp),
        }
    grid = list(sweep.h_grid)
    problems = [
        garnet_problem(garnet, *unit_data(sweep, unit, garnet, h), sweep.gamma) for h in grid
    ]
    # fits run on each data set, by config, with their seconds (reused fits included)
    fitted: list[dict[str, tuple[Any, float]]] = [{} for _ in grid]
    # every fit by its whole config: (result, metrics, seconds)
    made: list[dict[str, tuple[Any, dict[str, Any], float]]] = [{} for _ in grid]

    def fit_line(cfgs: list[Any], where: list[int]) -> list[tuple[Any, dict[str, Any], float]]:
        """Fit ``cfgs[i]`` on ``problems[where[i]]``, all at once: the gradient learners' loops
        run as one batched program (train.fit_problems; the same results as one by one, to
        rounding). A learner that builds on another's fit takes the fit of the same learner,
        settings and data: CSI the RCAL run (SPEC section 8: "CSI reuses that score
        function"), linear RCAL the Classif run it starts from; one not fitted yet (a line the
        sweep lacks, e.g. the RCAL step of CSI+state-only) is fitted first, all at once too.
        The seconds count the fits reused (a chain of reuses adds up)."""
        keys = [_builds_on(c) for c in cfgs]
        missing = [i for i, k in enumerate(keys) if k and k not in fitted[where[i]]]
        if missing:
            fit_line([_base_config(cfgs[i]) for i in missing], [where[i] for i in missing])
        step1 = [fitted[j].get(k or "", (None, 0.0)) for j, k in zip(where, keys, strict=True)]
        # a fit already made (a hidden step-1 fit of an earlier line, the same config) is not
        # made again
        todo = [
            i
            for i, (j, c) in enumerate(zip(where, cfgs, strict=True))
            if _config_key(c) not in made[j]
        ]
        outs = fit_problems(
            [cfgs[i] for i in todo],
            [problems[where[i]] for i in todo],
            [evaluator] * len(todo),
            [step1[i][0] for i in todo],
        )
        for i, (result, m) in zip(todo, outs, strict=True):
            j = where[i]
            seconds = m["seconds"] + step1[i][1]
            fitted[j][_fit_key(cfgs[i])] = (result, seconds)
            made[j][_config_key(cfgs[i])] = (result, m, seconds)
        out = [made[j][_config_key(c)] for j, c in zip(where, cfgs, strict=True)]
        return out

    found: dict[tuple[int, str], dict[str, Any]] = {}
    for name in sweep.algorithms:
        # one algorithm over the whole H_E grid at once
        cfgs = [unit_config(sweep, unit, name, h) for h in grid]
        outs = fit_line(cfgs, list(range(len(grid))))
        for h_e, (result, m, seconds) in zip(grid, outs, strict=True):
            found[(h_e, name)] = {
                "figure": unit.figure,
                "setting": fig.setting,
                "d": fig.d,
                "algo": name,
                "H_E": h_e,
                "garnet": unit.garnet,
                "dataset": unit.dataset,
                "T": m["T"],
                "T_policy": m.get("T_policy"),
                "T_mixture": m.get("T_mixture"),
                "seconds": seconds,
                "seed": data_seed(sweep, unit, h_e),
                "config_hash": config_hash,
                **{key: target.output(result) for key, target in targets.items()},
            }
    # the records in the order they always had: by H_E, then by algorithm
    return [found[(h, name)] for h in grid for name in sweep.algorithms]


def _fit_key(cfg: Any, algo: str | None = None) -> str:
    """Everything a learner's fit depends on besides the data (the ``csi_*`` fields concern
    CSI's step 2 only and are left out); ``algo`` replaces ``cfg.algo``."""
    fields = {k: v for k, v in dataclasses.asdict(cfg).items() if not k.startswith("csi_")}
    fields["algo"] = algo or cfg.algo
    if fields["algo"] == "classif":  # RCAL's terms are not Classif's: one Classif fit serves all
        for name in ("lam", "constraint", "rcal_lr"):
            fields.pop(name, None)
    return json.dumps(fields, sort_keys=True, default=str)


def _config_key(cfg: Any) -> str:
    """The whole config of a fit (CSI's step-2 fields included)."""
    return json.dumps(dataclasses.asdict(cfg), sort_keys=True, default=str)


def _base_config(cfg: Any) -> Any:
    """The config of the fit ``cfg``'s learner builds on (:func:`_builds_on`)."""
    if cfg.algo == "csi":
        return dataclasses.replace(cfg, algo=cfg.csi_score)
    return dataclasses.replace(cfg, algo="classif", constraint=[])


def _builds_on(cfg: Any) -> str | None:
    """The key of the fit ``cfg``'s learner starts from: CSI's step 1 (``csi_score`` with CSI's
    settings), linear RCAL's Classif warm start; None for the others."""
    if cfg.algo == "csi":
        return _fit_key(cfg, cfg.csi_score)
    if cfg.algo == "rcal" and cfg.score != "boosted":
        return _fit_key(cfg, "classif")
    return None


# what can move a sweep's numbers besides its code: the libraries' versions, and the CPU, whose
# vector units round reductions their own way. Boosted RCAL's trees amplify the last digit: the
# committed paper-v1 unit 8,3,2 recomputes within 2e-15 on another CPU on every line but
# boosted RCAL and CSI, which move by up to 0.05 in T; scikit-learn 1.8.0 and 1.9.x build other
# trees on the same unit
NUMERIC_LIBRARIES = ("numpy", "scipy", "scikit-learn", "torch")


def cpu_name() -> str:
    """The CPU as ``vendor family F model M`` (Linux, from ``/proc/cpuinfo``), else
    ``platform.processor()`` or ``platform.machine()``."""
    import platform

    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("vendor_id", "cpu family", "model", "model name") and key not in fields:
            fields[key] = value.strip()
    if "cpu family" in fields:
        return (
            f"{fields.get('vendor_id', '?')} family {fields['cpu family']} model "
            f"{fields.get('model', '?')} ({fields.get('model name', '?')})"
        )
    return platform.processor() or platform.machine() or "unknown"


def numeric_environment() -> dict[str, str]:
    """The installed versions of :data:`NUMERIC_LIBRARIES` (``"absent"`` for one that is not)
    and the CPU (``"cpu"``, :func:`cpu_name`)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in NUMERIC_LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    out["cpu"] = cpu_name()
    return out


def package_roots() -> dict[str, Path]:
    """Where ``lfd_torch``, ``lfd_torch.envs`` and ``lfd_torch.trainers`` come from: the folder
    above each package (symlinks resolved). In a checkout the three are one folder; an editable
    install with another checkout first on ``PYTHONPATH`` can mix two."""
    import importlib

    roots = {}
    for name in ("lfd_torch", "lfd_torch.envs", "lfd_torch.trainers"):
        module = importlib.import_module(name)
        roots[name] = Path(str(module.__file__)).resolve().parent.parent
    return roots


def code_version() -> str:
    """The git commit of this checkout (``+dirty`` with uncommitted changes to tracked files),
    or the package version outside a git checkout; ``+mixed`` when ``lfd_torch.envs`` or
    ``lfd_torch.trainers`` come from another folder than ``lfd_torch`` (:func:`package_roots`:
    the commit would not name the code that ran)."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    mixed = "+mixed" if len(set(package_roots().values())) > 1 else ""

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10, check=True
        )
        return done.stdout.strip()

    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import PackageNotFoundError, version

        try:
            return f"lfd_torch {version('lfd_torch')}{mixed}"
        except PackageNotFoundError:
            return "unknown" + mixed
    return commit + ("+dirty" if dirty else "") + mixed


class SweepMismatch(Exception):
    """The output directory holds a different sweep."""


class SweepLocked(Exception):
    """Another sweep holds the output directory's lock (``pid``: its process, None if unread)."""

    def __init__(self, out: Path, pid: int | None) -> None:
        who = f"pid {pid}" if pid is not None else "a process whose pid could not be read"
        super().__init__(
            f"{out} is in use by another sweep ({who}, lock {out / LOCK_FILE}); wait for it to "
            "end or use another --out"
        )
        self.out, self.pid = out, pid


class CorruptResults(ValueError):
    """``results.jsonl`` or ``sweep.json`` holds something that is not a record of the runner
    (the message names the file and line)."""


def _lock_holder(fd: int) -> int | None:
    """The pid the lock's holder wrote in the lock file; None if it has not (yet)."""
    deadline = time.monotonic() + 1.0
    while True:  # the holder writes its pid just after it takes the lock
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        if text.isdigit():
            return int(text)
        if time.monotonic() > deadline:
            return None
        time.sleep(0.02)


@contextmanager
def sweep_lock(out: Path) -> Iterator[Path]:
    """Hold the exclusive lock on the sweep directory ``out`` (created if missing) for the
    ``with`` block: ``flock(LOCK_EX | LOCK_NB)`` on ``out/.lock``, which then holds this
    process's pid. Raises :class:`SweepLocked` (naming the holder's pid) at once if another
    process holds it; nothing is written then. The lock goes with the process (a killed sweep
    leaves none behind); the file stays, empty, when the block ends. Without ``fcntl`` (not
    POSIX) there is no lock."""
    out = Path(out)
    if fcntl is None:
        yield out
        return
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SweepLocked(out, _lock_holder(fd)) from None
        os.ftruncate(fd, 0)
        write_all(fd, f"{os.getpid()}\n".encode())
        try:
            yield out
        finally:
            os.ftruncate(fd, 0)  # no holder; the lock itself goes with the close
    finally:
        os.close(fd)


def describe_environment(environment: dict[str, str]) -> str:
    """One :func:`numeric_environment` entry as ``name version, ..., cpu NAME``."""
    return ", ".join(f"{k} {v}" for k, v in environment.items())


# the lists of sweep.json that say what made the records
PROVENANCE = ("commits", "environments")


def merge_provenance(first: dict[str, Any], second: dict[str, Any]) -> dict[str, list[Any]]:
    """The :data:`PROVENANCE` lists of two ``sweep.json`` objects joined: ``first``'s entries,
    then ``second``'s that ``first`` lacks."""
    merged = {}
    for key in PROVENANCE:
        both = list(first.get(key, []))
        both += [v for v in second.get(key, []) if v not in both]
        merged[key] = both
    return merged


def records_by_unit(records: list[dict[str, Any]]) -> dict[tuple[int, int, int], list[dict]]:
    """``records`` grouped by unit (figure, Garnet, data set), in their order."""
    by: dict[tuple[int, int, int], list[dict[str, Any]]] = {}
    for r in records:
        by.setdefault((r["figure"], r["garnet"], r["dataset"]), []).append(r)
    return by


def check_record_hashes(records: list[dict[str, Any]], expected: str, where: Path) -> None:
    """:class:`CorruptResults` naming ``where`` when a record is not of sweep ``expected``
    (or names no sweep)."""
    for r in records:
        if r.get("config_hash") != expected:
            raise CorruptResults(
                f"{where}: a record of sweep {r.get('config_hash')}, not {expected}: another "
                "sweep's records"
            )


class ResultStore:
    """``results.jsonl`` + ``sweep.json`` in one directory.

    Appends are whole lines written on an ``O_APPEND`` file (``os.write`` until every byte is
    out) followed by ``fsync``; a write that fails is cut back off the file and raises, so no
    unit is recorded half. On open, a truncated last line (a kill mid-write) and units with
    missing records are dropped by an atomic rewrite, so every unit is either wholly there or
    absent; any other line that is not a record raises :class:`CorruptResults` naming it, before
    anything is written.
    """

    def __init__(self, out: Path, sweep: Sweep, *, force: bool = False) -> None:
        self.out, self.sweep, self.hash = out, sweep, sweep.config_hash()
        self.path = out / RESULTS
        self.per_unit = len(sweep.h_grid) * len(sweep.algorithms)
        out.mkdir(parents=True, exist_ok=True)
        meta = out / SWEEP_FILE
        old: dict[str, Any] = {}
        if (out / (RESULTS + ".gz")).exists() and not self.path.exists() and not force:
            # a committed folder keeps its records gzipped: running here would start over
            raise CorruptResults(
                f"{out} holds {RESULTS}.gz and no {RESULTS}: gunzip it to resume this sweep "
                "there (or use another --out)"
            )
        if self.path.is_file() and not meta.exists():
            if not force:
                raise CorruptResults(
                    f"{out} holds {RESULTS} but no {SWEEP_FILE}, so not which sweep made "
                    "them; restore its sweep.json, use another --out, or --force to start over"
                )
            self.path.unlink()
        if meta.exists():
            try:
                old = json.loads(meta.read_text())
                if not isinstance(old, dict):
                    raise ValueError(f"a JSON {type(old).__name__}, not an object")
            except ValueError as err:
                if not force:
                    why = err.msg if isinstance(err, json.JSONDecodeError) else str(err)
                    raise CorruptResults(
                        f"{meta}: not a sweep file ({why}); fix it, use another --out, or "
                        "--force to start over"
                    ) from None
                old = {}
            if old.get("hash") != self.hash:
                if not force:
                    raise SweepMismatch(
                        f"{out} holds a different sweep (hash {old.get('hash')}, this one "
                        f"{self.hash}); use another --out, the same arguments, or --force to "
                        "start over"
                    )
                self.path.unlink(missing_ok=True)
        # read the records before writing anything: a corrupt line stops here
        records, rewrite = self._read()
        # the code that writes records: a resumed sweep whose code changed is warned about
        # (its arguments are the same, so its hash is; its numbers may not be)
        # --force on the same sweep keeps its records, and so what made them
        same = old.get("hash") == self.hash
        commits = list(old.get("commits", [])) if same else []
        here = code_version()
        if commits and here not in commits:
            print(
                f"warning: {out} holds records of code {', '.join(commits)}; this is {here}. "
                "The new records may differ from the old ones; use another --out or --force "
                "to keep one code version per sweep",
                file=sys.stderr,
            )
        if here not in commits:
            commits.append(here)
        # and the library versions and CPU that write them (older sweeps have none)
        environments = list(old.get("environments", [])) if same else []
        now = numeric_environment()
        if environments and now not in environments:
            print(
                f"warning: {out} holds records made with "
                f"{describe_environment(environments[-1])}; this is "
                f"{describe_environment(now)}. Boosted RCAL's trees (and the last digits of "
                "other numbers) may differ; resume with the versions and CPU of the records to "
                "keep them one computation",
                file=sys.stderr,
            )
        if now not in environments:
            environments.append(now)
        atomic_write_text(
            meta,
            json.dumps(
                {
                    "hash": self.hash,
                    "sweep": sweep.to_json(),
                    "commits": commits,
                    "environments": environments,
                },
                indent=2,
            ),
        )
        self.done = self._recover(records, rewrite)

    def _read(self) -> tuple[list[dict[str, Any]], bool]:
        """The records of ``results.jsonl`` and whether its text needs a rewrite (a truncated
        last line); :class:`CorruptResults` for any other line that is not a record."""
        if not self.path.exists():
            return [], False
        text = self.path.read_text()
        lines = text.split("\n")
        records = []
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as err:
                if i == len(lines) - 1:
                    continue  # a kill cut the last write short
                raise CorruptResults(
                    f"{self.path}:{i + 1}: corrupt record ({err.msg}); fix or delete that line"
                ) from None
            if not isinstance(rec, dict):
                raise CorruptResults(
                    f"{self.path}:{i + 1}: expected a JSON object, got {type(rec).__name__}; "
                    "fix or delete that line"
                )
            missing = [k for k in ("figure", "garnet", "dataset") if k not in rec]
            if missing:
                raise CorruptResults(
                    f"{self.path}:{i + 1}: record lacks {', '.join(missing)}; fix or delete "
                    "that line"
                )
            if rec.get("config_hash", self.hash) != self.hash:
                raise CorruptResults(
                    f"{self.path}:{i + 1}: a record of sweep {rec['config_hash']}, not of this "
                    f"one ({self.hash}); the file mixes sweeps: use another --out"
                )
            records.append(rec)
        return records, bool(text) and not text.endswith("\n")

    def _recover(self, records: list[dict[str, Any]], rewrite: bool) -> set[tuple[int, int, int]]:
        counts: dict[tuple[int, int, int], int] = {}
        for r in records:
            k = (r["figure"], r["garnet"], r["dataset"])
            counts[k] = counts.get(k, 0) + 1
        done = {k for k, c in counts.items() if c == self.per_unit}
        kept = [r for r in records if (r["figure"], r["garnet"], r["dataset"]) in done]
        if len(kept) != len(records) or rewrite:
            atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))
        return done

    def append(self, records: list[dict[str, Any]]) -> None:
        """Append ``records`` whole: on a failed (or short, then stuck) write or fsync the file
        is cut back to its size before, and ``OSError`` is raised."""
        blob = "".join(json.dumps(r) + "\n" for r in records).encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            size = os.fstat(fd).st_size  # one writer (the lock): the end stays here
            try:
                write_all(fd, blob)
                os.fsync(fd)
            except OSError as err:
                try:
                    os.ftruncate(fd, size)
                    os.fsync(fd)
                except OSError:
                    pass  # the next open drops the partial unit
                raise OSError(
                    f"could not append {len(records)} records to {self.path} ({err}); the "
                    "unit is not recorded: rerun to resume"
                ) from err
        finally:
            os.close(fd)


def _progress(total: int, initial: int, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(
        total=total, initial=initial, desc="units", unit="unit", disable=not enabled, smoothing=0.1
    )


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class LogProgress:
    """Progress as plain lines, for a sweep whose stderr is a log file (``nohup``, a cluster
    job), where a tqdm bar would be one endless line of carriage returns.

    A line at most every ``interval`` seconds and one at the end, e.g.
    ``units 353/5000 (7.1%) | 18 this run in 0:03:30, 11.7 s a unit | ETA 15:03:35``: the
    rate counts only the units of this run (a resumed sweep's skipped units cost nothing).
    """

    def __init__(
        self,
        total: int,
        initial: int,
        *,
        interval: float = 60.0,
        stream: Any = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if interval <= 0:
            raise ValueError(f"interval must be > 0 seconds, got {interval}")
        self.total, self.n, self.initial = total, initial, initial
        self.interval, self.clock = interval, clock
        self.stream = stream if stream is not None else sys.stderr
        self.start = self.last = clock()

    def line(self) -> str:
        done = self.n - self.initial
        elapsed = self.clock() - self.start
        text = f"units {self.n}/{self.total} ({100.0 * self.n / max(self.total, 1):.1f}%)"
        if done > 0:
            per = elapsed / done
            text += f" | {done} this run in {_clock(elapsed)}, {per:.1f} s a unit"
            text += f" | ETA {_clock(per * (self.total - self.n))}"
        return text

    def _emit(self) -> None:
        print(self.line(), file=self.stream, flush=True)
        self.last = self.clock()

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.clock() - self.last >= self.interval:
            self._emit()

    def close(self) -> None:
        if self.n > self.initial:
            self._emit()


def run_sweep(
    sweep: Sweep,
    out: Path,
    *,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    force: bool = False,
    progress: bool | None = None,
    on_unit: Callable[[Unit], None] | None = None,
    lock: bool = True,
) -> ResultStore:
    """Run every unit of ``sweep`` not yet in ``out/results.jsonl``.

    ``progress``: None (default) shows a tqdm bar when stderr is a terminal and
    :class:`LogProgress` lines otherwise; True always the bar, False nothing.

    The arguments are checked first (:func:`check_sweep`, :func:`check_workers`: ``ValueError``,
    nothing written); then ``out`` is locked for the run (:func:`sweep_lock`: another sweep
    there raises :class:`SweepLocked`). ``lock=False`` is for a caller that holds the lock.
    """
    check_sweep(sweep)
    check_workers(workers)
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if lock:
        with sweep_lock(out):
            return _run_sweep(sweep, Path(out), workers, backend, address, force, progress, on_unit)
    return _run_sweep(sweep, Path(out), workers, backend, address, force, progress, on_unit)


def _run_sweep(
    sweep: Sweep,
    out: Path,
    workers: int | None,
    backend: str,
    address: str | None,
    force: bool,
    progress: bool | None,
    on_unit: Callable[[Unit], None] | None,
) -> ResultStore:
    store = ResultStore(out, sweep, force=force)
    todo = [u for u in units_of(sweep) if u.key not in store.done]
    total = len(units_of(sweep))
    if progress is None and not sys.stderr.isatty():
        bar: Any = LogProgress(total, len(store.done))  # a log file: plain lines, no bar
    else:
        bar = _progress(total, len(store.done), progress is not False)
    workers = workers or os.cpu_count() or 1
    start = time.perf_counter()
    try:
        if backend == "ray":
            _run_ray(sweep, store, todo, address, bar, on_unit)
        else:
            _run_local(sweep, store, todo, workers, bar, on_unit)
    finally:
        bar.close()
    store.seconds = time.perf_counter() - start  # type: ignore[attr-defined]
    return store


def _watch_parent(parent: int, interval: float = 0.5) -> None:
    while os.getppid() == parent:
        time.sleep(interval)
    os._exit(1)  # reparented: the sweep is gone


def _die_with_parent(parent: int) -> None:
    """Pool worker initializer: the worker dies with the sweep process ``parent``, killed or
    not (a worker blocks on the task queue forever otherwise, and runs its unit for nothing).

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, then a check that ``parent`` did not die
    before it. Elsewhere (or if prctl fails) a daemon thread that polls ``os.getppid()`` and
    exits when it changes. The signal follows the parent *thread* that started the worker: the
    sweep submits (and the pool starts workers) from the thread that runs :func:`run_sweep`,
    which outlives the pool.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0:  # 1: PR_SET_PDEATHSIG
                raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
        except (OSError, AttributeError):
            pass  # the watch thread below
        else:
            if os.getppid() != parent:  # the parent died before the prctl
                os._exit(1)
            return
    threading.Thread(target=_watch_parent, args=(parent,), name="parent-watch", daemon=True).start()


def _run_local(
    sweep: Sweep,
    store: ResultStore,
    todo: Iterable[Unit],
    workers: int,
    bar: Any,
    on_unit: Callable[[Unit], None] | None,
) -> None:
    todo = list(todo)
    if workers == 1:
        for unit in todo:
            store.append(run_unit(sweep, unit, store.hash))
            bar.update(1)
            if on_unit:
                on_unit(unit)
        return
    # spawn: workers start clean (no inherited OpenMP state, nor the lock's descriptor); one
    # torch thread each; they die with this process
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=_die_with_parent,
        initargs=(os.getpid(),),
    ) as pool:
        pending: dict[Future, Unit] = {}
        queue = iter(todo)
        try:
            for unit in queue:
                pending[pool.submit(run_unit, sweep, unit, store.hash)] = unit
                if len(pending) >= 2 * workers:
                    break
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    unit = pending.pop(fut)
                    store.append(fut.result())
                    bar.update(1)
                    if on_unit:
                        on_unit(unit)
                    nxt = next(queue, None)
                    if nxt is not None:
                        pending[pool.submit(run_unit, sweep, nxt, store.hash)] = nxt
        except BaseException:
            for fut in pending:  # a failed unit or write: stop, do not wait for the queue
                fut.cancel()
            raise


def _run_ray(
    sweep: Sweep,
    store: ResultStore,
    todo: Iterable[Unit],
    address: str | None,
    bar: Any,
    on_unit: Callable[[Unit], None] | None,
) -> None:
    try:
        import ray
    except ImportError as err:
        raise RuntimeError('the ray backend needs ray: pip install -e ".[ray]"') from err
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(run_unit)
    refs = {remote.remote(sweep, unit, store.hash): unit for unit in todo}
    while refs:
        ready, _ = ray.wait(list(refs), num_returns=1)
        for ref in ready:
            unit = refs.pop(ref)
            store.append(ray.get(ref))
            bar.update(1)
            if on_unit:
                on_unit(unit)
