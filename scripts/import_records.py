"""Reuse a sweep's records in another sweep that would compute the same numbers.

A ``--figure transfer`` sweep's records hold, besides ``T_transfer`` and ``T_gamma``, exactly
the fields that the same preset's sweep of figures 7 and 8 writes (a transfer sweep scores the
same fits on more models). This copies the complete units of ``SRC`` into the sweep ``--out``
described by the experiments flags that follow, so that it does not run them again::

    python scripts/import_records.py runs/bridging-paper-transfer \\
        --preset paper --figure all --out runs/bridging-paper
    python -m lfd_torch.experiments --preset paper --figure all --out runs/bridging-paper

The copied records are the target's numbers only where the code and library versions that made
them give the same numbers as the target's: check a unit of the source with
``scripts/check_records.py`` first (the committed transfer run's boosted lines are not
reproduced on another CPU). A source whose ``sweep.json`` names no library versions and CPU,
or others than this environment's, is imported with a warning that says so.

The two sweeps must agree on everything but their figures (the source's a subset of the
target's) and ``transfer``; the copied records lose the transfer scores, take the target's hash,
and the target's ``sweep.json`` lists the source's code versions. Units the target already
holds are left as they are. The target's lock is held while it writes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lfd_torch.atomic import atomic_write_text
from lfd_torch.experiments.__main__ import build_parser, sweep_from_args
from lfd_torch.experiments.aggregate import TRANSFER_STATS, load_records, records_file
from lfd_torch.experiments.figures import Sweep
from lfd_torch.experiments.runner import (
    RESULTS,
    SWEEP_FILE,
    ResultStore,
    SweepLocked,
    SweepMismatch,
    check_record_hashes,
    describe_environment,
    merge_provenance,
    numeric_environment,
    records_by_unit,
    sweep_lock,
)

# the sweep fields that may differ between the two (the rest make the numbers)
FREE = ("figures", "transfer")


def import_records(src: Path, out: Path, target: Sweep) -> int:
    """Copy ``src``'s complete units into the sweep ``target`` at ``out``; the number of units
    copied. ``ValueError`` (one line) when the sweeps could give different numbers."""
    if not (src / SWEEP_FILE).is_file():
        raise ValueError(f"{src / SWEEP_FILE} does not exist: not a sweep folder")
    meta = json.loads((src / SWEEP_FILE).read_text())
    source = Sweep(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["sweep"].items()})
    if source.config_hash() != meta["hash"]:
        raise ValueError(f"{src / SWEEP_FILE}: its hash is not its sweep's; a damaged file")
    a, b = source.to_json(), target.to_json()
    differ = sorted(k for k in set(a) | set(b) if k not in FREE and a.get(k) != b.get(k))
    if differ:
        raise ValueError(
            f"{src} is another protocol: it differs from the target in {', '.join(differ)}"
        )
    environments = meta.get("environments") or []
    if numeric_environment() not in environments:
        made = "; ".join(describe_environment(e) for e in environments)
        print(
            f"warning: {src}'s records were made with "
            f"{made or 'library versions and a CPU its sweep.json does not name'}, not this "
            "environment's: run scripts/check_records.py on a unit of it before relying on them",
            file=sys.stderr,
        )
    if not set(source.figures) <= set(target.figures):
        raise ValueError(
            f"{src} holds figures {list(source.figures)}, not all among the target's "
            f"{list(target.figures)}"
        )
    # the source's complete units, read without writing to it (it may be running, or read-only)
    path = records_file(src, RESULTS)  # a committed folder keeps them gzipped
    if not path.exists():
        raise ValueError(f"{path} does not exist: the source holds no records")
    records = load_records(path)  # a running source's cut last line is left out
    check_record_hashes(records, meta["hash"], path)
    by_unit = records_by_unit(records)
    per_unit = len(source.h_grid) * len(source.algorithms)
    complete = {k for k, rs in by_unit.items() if len(rs) == per_unit}
    with sweep_lock(out):
        store = ResultStore(out, target)
        # what made the copied records goes into sweep.json before them: an import cut short
        # leaves no record without its provenance
        here = json.loads((out / SWEEP_FILE).read_text())
        merged = {**here, **merge_provenance(meta, here)}
        atomic_write_text(out / SWEEP_FILE, json.dumps(merged, indent=2))
        copied = 0
        for key in sorted(complete - store.done):
            unit = by_unit[key]
            for r in unit:
                for stat in TRANSFER_STATS:
                    r.pop(stat, None)
                r["config_hash"] = store.hash
            store.append(unit)
            copied += 1
    return copied


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("src", type=Path, help="the directory of the sweep whose records to copy")
    args, rest = p.parse_known_args(argv)
    flags = build_parser().parse_args(rest)
    if flags.out is None:
        print("error: --out names the target sweep's directory", file=sys.stderr)
        return 2
    try:
        n = import_records(args.src, Path(flags.out), sweep_from_args(flags))
    except (ValueError, OSError, SweepLocked, SweepMismatch) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{n} units copied from {args.src} to {flags.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
