"""Time a fixed small piece of the paper protocol for this checkout and an older commit.

Both codes run the same sweep units of ``--preset paper-v1`` (or ``--preset NAME``, which
both commits must know; by default figure 7: one Garnet x
two data sets; figure 6: one Garnet x one data set), one after the other, each in a fresh
process with one torch thread, as a sweep worker runs them; imports and a warm-up unit are
left out of the timing (a worker pays them once for thousands of units). The old commit is
checked out with ``git worktree`` into a temporary folder and removed afterwards.

It prints the seconds per unit of each figure, the ratio, how many records differ, and the
projected wall time of the whole protocol (5 figures x 100 Garnets x 10 data sets) on this
machine's cores: a figure's units take its measured time, the d = 2 figures not measured take
figure 7's, and the workers scale linearly over the cores.

    python scripts/bench_protocol.py --baseline f5a3d48
    python scripts/bench_protocol.py --figures 6,7,8,9,10 --json bench.json
    python scripts/bench_protocol.py --baseline cfda5dd --preset paper --figures 6,7,8,9,10
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
UNITS_PER_FIGURE = 100 * 10  # the paper protocol: 100 Garnets x 10 data sets
PROTOCOL_FIGURES = (6, 7, 8, 9, 10)
DEFAULT_UNITS = "7:0:0,7:0:1,6:0:0"


def _worker(tree: str, units: str, preset: str) -> None:
    """Run in a subprocess: import ``tree``'s lfd_torch, warm up, time each unit."""
    sys.path.insert(0, tree)
    import torch

    import lfd_torch

    if (Path(tree) / "trainers" / "__init__.py").exists():
        # the layout with envs/ and trainers/ at the top: they are lfd_torch.envs and
        # lfd_torch.trainers of this tree (not those an editable install of another maps)
        lfd_torch.__path__.insert(1, tree)
    import lfd_torch.envs
    import lfd_torch.trainers

    for module in (lfd_torch, lfd_torch.envs, lfd_torch.trainers):
        if not Path(str(module.__file__)).resolve().is_relative_to(Path(tree).resolve()):
            raise SystemExit(f"imported {module.__file__}, not the code under {tree}")
    from lfd_torch.experiments import figures
    from lfd_torch.experiments.figures import Sweep
    from lfd_torch.experiments.runner import Unit, run_unit

    presets = dict(getattr(figures, "PRESETS", {}))
    # older commits name no paper-v1: their defaults are it (they called it "paper")
    presets.setdefault("paper-v1", {})
    if preset not in presets:
        raise SystemExit(f"the code under {tree} has no preset {preset!r} ({', '.join(presets)})")

    torch.set_num_threads(1)
    todo = [Unit(*map(int, u.split(":"))) for u in units.split(",")]
    # warm-up: every learner of every figure measured, on a tiny setting (imports, caches)
    for figure in sorted({u.figure for u in todo}):
        small = {"h_grid": (5,), "steps": 2, "boost_steps": 2, "solver_iterations": 1}
        tiny = Sweep(**{**presets[preset], "figures": (figure,), **small})
        run_unit(tiny, Unit(figure, 0, 0), "warm-up")
    sweep = Sweep(**presets[preset])
    out = []
    for unit in todo:
        start = time.perf_counter()
        records = run_unit(sweep, unit, "bench")
        seconds = time.perf_counter() - start
        out.append(
            {
                "unit": list(unit.key),
                "seconds": seconds,
                "T": {f"{r['algo']}@{r['H_E']}": r["T"] for r in records},
            }
        )
    print(json.dumps(out))


def _run(tree: Path, units: str, preset: str) -> list[dict]:
    done = subprocess.run(
        [sys.executable, __file__, "--worker", str(tree), "--units", units, "--preset", preset],
        capture_output=True,
        text=True,
        cwd=tree,
        env={**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
    )
    if done.returncode != 0:
        raise SystemExit(f"the run under {tree} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _per_figure(rows: list[dict]) -> dict[int, float]:
    sums: dict[int, list[float]] = {}
    for r in rows:
        sums.setdefault(r["unit"][0], []).append(r["seconds"])
    return {f: sum(v) / len(v) for f, v in sums.items()}


def _protocol_hours(per_unit: dict[int, float], cores: int) -> float:
    d2 = per_unit.get(7, next(iter(per_unit.values())))
    total = sum(per_unit.get(f, d2) * UNITS_PER_FIGURE for f in PROTOCOL_FIGURES)
    return total / cores / 3600


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="f5a3d48", help="the older commit to compare")
    parser.add_argument(
        "--units",
        default=DEFAULT_UNITS,
        help="figure:garnet:dataset units, comma-separated (default: %(default)s)",
    )
    parser.add_argument(
        "--figures",
        default=None,
        help="instead of --units: one unit (Garnet 0, data set 0) of each of these figures",
    )
    parser.add_argument(
        "--preset", default="paper-v1", help="the sweep preset of the units (default paper-v1)"
    )
    parser.add_argument("--cores", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json", default=None, help="also write the measurements here")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    units = args.units
    if args.figures:
        units = ",".join(f"{int(f)}:0:0" for f in args.figures.split(","))
    if args.worker:
        _worker(args.worker, units, args.preset)
        return
    if "6" not in {u.split(":")[0] for u in units.split(",")}:
        print("note: no figure 6 unit: the projection takes figure 6 at figure 7's cost")
    with tempfile.TemporaryDirectory(prefix="lfd-bench-") as tmp:
        old_tree = Path(tmp) / "baseline"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old_tree), args.baseline],
            check=True,
            capture_output=True,
        )
        try:
            old = _run(old_tree, units, args.preset)
        finally:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old_tree)],
                capture_output=True,
            )
    new = _run(ROOT, units, args.preset)
    old_fig, new_fig = _per_figure(old), _per_figure(new)
    print(f"{'figure':>6} {'baseline s/unit':>16} {'this s/unit':>12} {'speed-up':>9}")
    for f in sorted(old_fig):
        print(f"{f:>6} {old_fig[f]:>16.2f} {new_fig[f]:>12.2f} {old_fig[f] / new_fig[f]:>8.2f}x")
    old_total = sum(r["seconds"] for r in old)
    new_total = sum(r["seconds"] for r in new)
    moved = [
        (tuple(o["unit"]), k, o["T"][k], n["T"].get(k))
        for o, n in zip(old, new, strict=True)
        for k in o["T"]
        if n["T"].get(k) is None or abs(o["T"][k] - n["T"][k]) > 1e-9
    ]
    n_records = sum(len(o["T"]) for o in old)
    hours_old = _protocol_hours(old_fig, args.cores)
    hours_new = _protocol_hours(new_fig, args.cores)
    print(f"all units: {old_total:.1f} s -> {new_total:.1f} s, {old_total / new_total:.2f}x")
    print(
        f"records whose T differs by more than 1e-9: {len(moved)} of {n_records}"
        + "".join(f"\n  {u} {k}: {a:.6f} -> {b}" for u, k, a, b in moved[:20])
    )
    print(
        f"projected paper protocol on {args.cores} cores: baseline {hours_old:.2f} h, "
        f"this code {hours_new:.2f} h"
    )
    if args.json:
        from lfd_torch.atomic import atomic_write_text

        atomic_write_text(
            Path(args.json),
            json.dumps(
                {
                    "baseline": args.baseline,
                    "units": units,
                    "cores": args.cores,
                    "baseline_runs": old,
                    "runs": new,
                    "projected_hours": {"baseline": hours_old, "this": hours_new},
                    "moved": len(moved),
                },
                indent=1,
            ),
        )


if __name__ == "__main__":
    main()
