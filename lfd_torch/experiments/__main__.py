"""``python -m lfd_torch.experiments``: reproduce the paper's Figures 6-10 (SPEC section 8).

    python -m lfd_torch.experiments --preset quick --figure all --out runs/bridging-quick
    python -m lfd_torch.experiments --preset paper --figure 7 --workers 2
    python -m lfd_torch.experiments --preset quick --figure transfer

``--figure transfer`` runs figures 7 and 8 (settings 1 and 2, d = 2) and scores every output on
two changed Garnets as well (docs/spec.md section 9): ``T_transfer`` (Garnet p + 10,000's
dynamics) and ``T_gamma`` (the discount 0.99), with ``transfer.png`` and ``transfer.md``.

Every preset value can be overridden by a flag. Results go to ``OUT/results.jsonl`` (resumable:
rerun the same command after a kill), then ``summary.csv``, ``fig{N}.png`` and ``claims.md``.

Every argument is checked before anything is written, and one sweep at a time writes to an
``OUT`` (it holds ``OUT/.lock``); a refusal (a bad argument, ``OUT`` in use, a different sweep
there, a corrupt record) is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from lfd_torch.experiments.figures import (
    ALGORITHMS,
    EXTRA_ALGORITHMS,
    PRESETS,
    TRANSFER_FIGURES,
    Sweep,
    constrained_lines,
)
from lfd_torch.experiments.runner import (
    CorruptResults,
    SweepLocked,
    SweepMismatch,
    check_sweep,
    check_workers,
    run_sweep,
    sweep_lock,
)


def _ints(text: str, flag: str = "a comma list") -> tuple[int, ...]:
    """``"5,10,20"`` as integers; an empty list or an empty item (``"5,,10"``) is refused, as a
    typo that would otherwise run another sweep than the one meant."""
    items = [x.strip() for x in text.split(",")]
    if not any(items):
        raise ValueError(f"{flag} is empty: give a comma list such as 5,10,20")
    out = []
    for x in items:
        if not x:
            raise ValueError(
                f"{flag}: {text!r} has an empty item; give a comma list such as 5,10,20"
            )
        try:
            out.append(int(x))
        except ValueError:
            raise ValueError(f"{flag}: {x!r} is not an integer") from None
    return tuple(out)


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): exit code 2 as usual."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="python -m lfd_torch.experiments",
        description="Reproduce the experiment of Piot, Geist & Pietquin (TNNLS 2017), Section V.",
    )
    p.add_argument(
        "--figure",
        default="all",
        help="6, 7, 8, 9, 10, a comma list, all, or transfer (figures 7 and 8, every output also "
        "scored on a Garnet with other dynamics and with the discount 0.99)",
    )
    p.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    p.add_argument(
        "--algorithms",
        default=None,
        help=f"comma list from {','.join((*ALGORITHMS, *EXTRA_ALGORITHMS))}, or BASE+PRIOR "
        "lines (BASE one of RCAL, RCAL-linear, CSI, CSI-linear; PRIOR a --constraint of "
        "python -m lfd_torch.train, e.g. CSI+state-only:10)",
    )
    p.add_argument(
        "--constraints",
        default=None,
        help="comma list of reward priors NAME[:WEIGHT]: each adds the lines CSI+PRIOR and "
        "CSI-linear+PRIOR to the figures (e.g. state-only: the state-only prior at its default "
        "weight 10)",
    )
    p.add_argument("--h-grid", default=None, help="H_E values, e.g. 5,10,20,50,100,200")
    for name in (
        "n_garnets",
        "n_datasets",
        "l_e",
        "l_ne",
        "h_ne",
        "steps",
        "boost_steps",
        "solver_iterations",
        "seed",
    ):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=None)
    p.add_argument(
        "--boost-depth",
        type=_depth,
        default=None,
        help="max depth of boosted RCAL's trees, or auto: ceil(log2(S A / 2)), 8 at d=2 and 12 "
        "at d=3 (paper preset: auto; paper-v1: 6)",
    )
    p.add_argument("--gamma", type=float, default=None)
    p.add_argument(
        "--shared-data",
        action="store_true",
        default=None,
        help="figures of the same d draw the same data sets on a Garnet (default: each "
        "figure its own, as the committed paper run)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="results directory (default runs/bridging-PRESET, runs/bridging-PRESET-transfer)",
    )
    p.add_argument("--workers", type=int, default=None, help="processes (default: the cores)")
    p.add_argument("--backend", default="local", choices=("local", "ray"))
    p.add_argument("--address", default=None, help="Ray cluster address (with --backend ray)")
    p.add_argument("--force", action="store_true", help="discard results of a different sweep")
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress (default: a bar on a terminal, a plain line a minute into a log file)",
    )
    p.add_argument("--no-report", action="store_true", help="skip summary, figures and claims")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: write summary, figures and claims from the records already in OUT "
        "(e.g. of a sweep still running or interrupted)",
    )
    return p


def _depth(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or auto, got {text!r}") from None


def sweep_from_args(args: argparse.Namespace) -> Sweep:
    values = dict(PRESETS[args.preset])
    if args.figure == "transfer":
        values.update(figures=TRANSFER_FIGURES, transfer=True)
    elif args.figure != "all":
        values["figures"] = _ints(args.figure, "--figure")
    if args.algorithms:
        values["algorithms"] = tuple(a.strip() for a in args.algorithms.split(",") if a.strip())
    if args.constraints:
        priors = tuple(c.strip() for c in args.constraints.split(",") if c.strip())
        if not priors:
            raise ValueError("--constraints names nothing")
        base = tuple(values.get("algorithms", ALGORITHMS))
        values["algorithms"] = base + tuple(x for x in constrained_lines(priors) if x not in base)
    if args.h_grid is not None:
        values["h_grid"] = _ints(args.h_grid, "--h-grid")
    for f in dataclasses.fields(Sweep):
        if getattr(args, f.name, None) is not None and f.name not in (
            "figures",
            "algorithms",
            "h_grid",
        ):
            values[f.name] = getattr(args, f.name)
    return check_sweep(Sweep(**values))


def _fail(err: BaseException | str, code: int = 2) -> int:
    text = " ".join(str(err).split())  # one line, whatever the message holds
    print(f"error: {text}", file=sys.stderr)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:  # every argument, before anything is written
        sweep = sweep_from_args(args)
        check_workers(args.workers)
        if args.address is not None and args.backend != "ray":
            raise ValueError("--address is for --backend ray")
    except ValueError as err:
        return _fail(err)
    suffix = "-transfer" if sweep.transfer else ""
    out = Path(args.out or f"runs/bridging-{args.preset}{suffix}")
    blocker = next((p for p in (out, *out.parents) if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        return _fail(f"--out {out}: {blocker} is a file, not a directory; give a directory")
    if args.report_only:
        from lfd_torch.experiments.aggregate import load_records, records_file, write_report
        from lfd_torch.experiments.runner import RESULTS

        path = records_file(out, RESULTS)  # a committed folder keeps them gzipped
        # read once: a running sweep keeps appending, and the count must be the report's; no
        # lock (it writes no records)
        try:
            records = load_records(path) if path.exists() else []
        except ValueError as err:  # a corrupt line, named
            return _fail(err)
        if not records:
            return _fail(f"no records in {path}: run the sweep first")
        write_report(records, out)
        print(f"report of {len(records)} records in {path}")
        return 0
    start = time.perf_counter()
    try:
        with sweep_lock(out):  # for the run and its report
            store = run_sweep(
                sweep,
                out,
                workers=args.workers,
                backend=args.backend,
                address=args.address,
                force=args.force,
                progress=False if args.no_progress else None,
                lock=False,
            )
            wall = time.perf_counter() - start
            from lfd_torch.experiments.aggregate import load_records, write_report

            try:
                records = load_records(store.path)  # read once, for the report and the count
            except ValueError as err:
                return _fail(err)
            if not args.no_report:
                write_report(records, out)
    except (SweepLocked, SweepMismatch, CorruptResults) as err:
        return _fail(err)
    except OSError as err:  # e.g. a record that could not be written: nothing half recorded
        return _fail(err, 1)
    figs = ",".join(str(f) for f in sweep.figures)
    print(f"figures {figs}: {len(records)} records in {store.path} | {wall:.1f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
