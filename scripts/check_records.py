"""Recompute sweep units with this checkout's code and compare them with the stored records.

Same seed, same numbers: a unit (figure, Garnet, data set) recomputed from ``OUT/sweep.json``
must give every field of its records in ``OUT/results.jsonl`` (or ``results.jsonl.gz``) exactly,
except ``seconds``; ``--tol X`` accepts numbers within ``X`` of the stored ones (code that rounds
differently, e.g. the CSR evaluation of T at d = 3, moves figure 6's T by about 1e-16). Use it on
a few units before resuming a long sweep with newer code, or to check someone's results.

    python scripts/check_records.py runs/bridging-paper --unit 7,3,4 --unit 9,0,0
    python scripts/check_records.py docs/figures/paper-v1 --unit 6,0,0 --tol 1e-12

Exit code 0 when every unit matches, 1 when one differs (the differences are printed), 2 when a
unit is not in the records.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from lfd_torch.experiments.aggregate import load_records, records_file
from lfd_torch.experiments.figures import Sweep
from lfd_torch.experiments.runner import RESULTS, SWEEP_FILE, Unit, run_unit


def _sweep(meta: dict) -> Sweep:
    raw = dict(meta["sweep"])
    for name in ("figures", "algorithms", "h_grid"):
        raw[name] = tuple(raw[name])
    sweep = Sweep(**raw)
    if sweep.config_hash() != meta["hash"]:
        raise ValueError(
            f"sweep.json's hash {meta['hash']} is not its sweep's {sweep.config_hash()}"
        )
    return sweep


def _same(stored: object, now: object, tol: float) -> bool:
    """Equal, or (with ``tol``) two floats within ``tol`` of each other."""
    if stored == now:
        return True
    if isinstance(stored, float) and isinstance(now, float) and math.isnan(stored):
        return math.isnan(now)  # a NaN recomputed is the same NaN
    numbers = (float, int)
    if tol > 0 and isinstance(stored, numbers) and isinstance(now, numbers):
        return abs(float(stored) - float(now)) <= tol
    return False


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="a sweep's output directory")
    parser.add_argument(
        "--unit", action="append", required=True, help="FIGURE,GARNET,DATASET (repeatable)"
    )
    parser.add_argument(
        "--tol",
        type=float,
        default=0.0,
        help="accept numbers within this of the stored ones (default 0: exactly)",
    )
    args = parser.parse_args()
    if not args.tol >= 0:
        parser.error(f"--tol {args.tol}: must be >= 0")
    units = []
    for text in args.unit:
        try:
            fig, p, q = (int(x) for x in text.split(","))
        except ValueError:
            print(f"--unit {text!r}: expected FIGURE,GARNET,DATASET, e.g. 7,3,4", file=sys.stderr)
            return 2
        units.append((fig, p, q))
    if not (args.out / SWEEP_FILE).is_file():
        print(
            f"{args.out / SWEEP_FILE}: no such file; give a sweep's output directory (the --out "
            "of python -m lfd_torch.experiments)",
            file=sys.stderr,
        )
        return 2
    path = records_file(args.out, RESULTS)
    try:
        meta = json.loads((args.out / SWEEP_FILE).read_text())
        sweep = _sweep(meta)
        if not path.exists():
            raise ValueError(f"{path}: no records there (nor {path.name}.gz)")
        stored = load_records(path)
    except (ValueError, KeyError, TypeError) as err:  # bad input, not a difference: exit 2
        print(f"check_records: {args.out}: {err}", file=sys.stderr)
        return 2
    status = 0
    for fig, p, q in units:
        old = [r for r in stored if (r["figure"], r["garnet"], r["dataset"]) == (fig, p, q)]
        if not old:
            print(f"unit {fig},{p},{q}: not in {path}", file=sys.stderr)
            return 2
        new = run_unit(sweep, Unit(fig, p, q), meta["hash"])
        by_key = {(r["algo"], r["H_E"]): r for r in new}
        diffs = []
        for r in old:
            mine = by_key.get((r["algo"], r["H_E"]), {})
            diffs += [
                f"{r['algo']} H_E={r['H_E']} {k}: stored {r[k]!r}, now {mine.get(k)!r}"
                for k in r
                if k != "seconds" and not _same(r[k], mine.get(k), args.tol)
            ]
        if len(new) != len(old):
            diffs.append(f"{len(old)} stored records, {len(new)} now")
        print(f"unit {fig},{p},{q}: " + ("the same" if not diffs else f"{len(diffs)} differences"))
        for line in diffs:
            print("  " + line)
        status = status or (1 if diffs else 0)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
