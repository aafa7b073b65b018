"""Carry a long sweep across machines as write-once gzipped parts of whole Garnet blocks.

A sweep that takes longer than one machine lives (the corrected paper run: about 13 hours on
2 cores) can keep its finished records in a folder that is committed or copied along, and be
resumed from it elsewhere. ``save`` writes each block of ``--block`` Garnets of a figure whose
units are all complete as ``fig{F}-g{LO}-{HI}.jsonl.gz`` (written once and never rewritten, so
a repository that holds the folder grows by the records alone), beside a copy of ``sweep.json``.
``restore`` puts a folder's parts back into a run directory, adding only units it lacks, so
that the runner resumes after them::

    python scripts/sweep_parts.py save runs/bridging-paper docs/figures/paper/parts
    python scripts/sweep_parts.py restore docs/figures/paper/parts runs/bridging-paper
    python -m lfd_torch.experiments --preset paper --figure all --out runs/bridging-paper

Both refuse folders of another sweep (another hash). Parts are gzipped with a zero timestamp:
the same records give the same bytes. Exit code 2 with one line on bad input.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path
from typing import Any

from lfd_torch.atomic import atomic_write_bytes, atomic_write_text
from lfd_torch.experiments.aggregate import load_records, records_file
from lfd_torch.experiments.runner import (
    RESULTS,
    SWEEP_FILE,
    SweepLocked,
    check_record_hashes,
    merge_provenance,
    numeric_environment,
    records_by_unit,
    sweep_lock,
)

Key = tuple[int, int, int]


def _meta(folder: Path) -> dict[str, Any]:
    path = folder / SWEEP_FILE
    if not path.exists():
        raise ValueError(f"{path} does not exist: not a sweep folder")
    meta = json.loads(path.read_text())
    if not isinstance(meta, dict) or "hash" not in meta or "sweep" not in meta:
        raise ValueError(f"{path}: not a sweep file (no hash or sweep)")
    return meta


def _merge_meta(into: Path, meta: dict[str, Any]) -> None:
    """Write ``meta`` as ``into/sweep.json``, keeping the code versions and environments that
    either lists (:func:`~lfd_torch.experiments.runner.merge_provenance`) and the parts'
    ``made_in``."""
    path = into / SWEEP_FILE
    merged = dict(meta)
    if path.exists():
        old = _meta(into)
        if old["hash"] != meta["hash"]:
            raise ValueError(
                f"{into} holds sweep {old['hash']}, the source {meta['hash']}: another sweep"
            )
        merged = {**old, **meta, **merge_provenance(old, meta)}
        if "made_in" in old:
            merged["made_in"] = old["made_in"]
    atomic_write_text(path, json.dumps(merged, indent=2))


def _per_unit(meta: dict[str, Any]) -> int:
    s = meta["sweep"]
    return len(s["h_grid"]) * len(s["algorithms"])


def part_name(figure: int, lo: int, hi: int) -> str:
    return f"fig{figure}-g{lo:03d}-{hi - 1:03d}.jsonl.gz"


def save(run: Path, parts: Path, block: int) -> list[str]:
    """Write ``run``'s complete, not yet saved Garnet blocks into ``parts``; their names."""
    meta = _meta(run)
    path = records_file(run, RESULTS)
    records = load_records(path) if path.exists() else []
    check_record_hashes(records, meta["hash"], path)
    parts.mkdir(parents=True, exist_ok=True)
    _merge_meta(parts, meta)
    by = records_by_unit(records)
    per_unit, s = _per_unit(meta), meta["sweep"]
    n_garnets, n_datasets = s["n_garnets"], s["n_datasets"]
    written = []
    for figure in s["figures"]:
        for lo in range(0, n_garnets, block):
            hi = min(lo + block, n_garnets)
            name = part_name(figure, lo, hi)
            keys = [(figure, g, q) for g in range(lo, hi) for q in range(n_datasets)]
            if not all(len(by.get(k, ())) == per_unit for k in keys):
                continue
            text = "".join(json.dumps(r) + "\n" for k in keys for r in by[k])
            blob = gzip.compress(text.encode(), mtime=0)
            if (parts / name).exists():  # written once; the run must still hold the same
                if (parts / name).read_bytes() != blob:
                    raise ValueError(
                        f"{parts / name} differs from {path}'s records of those units: the "
                        "run was recomputed (or the part damaged); check both with "
                        "scripts/check_records.py"
                    )
                continue
            atomic_write_bytes(parts / name, blob)
            written.append(name)
    if written:
        # which environment made each part: the run's latest (a runner that records none ran
        # where this runs, in the usual setup: the same machine and virtual environment)
        env = (meta.get("environments") or [numeric_environment()])[-1]
        here = _meta(parts)
        environments = list(here.get("environments", []))
        if env not in environments:
            environments.append(env)
        made_in = dict(here.get("made_in", {}))
        made_in.update({name: environments.index(env) for name in written})
        atomic_write_text(
            parts / SWEEP_FILE,
            json.dumps({**here, "environments": environments, "made_in": made_in}, indent=2),
        )
    return written


def restore(parts: Path, run: Path) -> int:
    """Add the units of ``parts`` that ``run`` lacks to ``run``'s records; how many."""
    meta = _meta(parts)
    per_unit = _per_unit(meta)
    # every part read and checked before anything is written
    units: dict[Key, list[dict[str, Any]]] = {}
    for part in sorted(parts.glob("fig*-g*-*.jsonl.gz")):
        records = load_records(part)
        check_record_hashes(records, meta["hash"], part)
        for k, rs in records_by_unit(records).items():
            if len(rs) != per_unit:
                raise ValueError(f"{part}: unit {k} has {len(rs)} records, not {per_unit}")
            units.setdefault(k, rs)
    run.mkdir(parents=True, exist_ok=True)
    with sweep_lock(run):
        path = run / RESULTS
        held = _meta(run)["hash"] if (run / SWEEP_FILE).exists() else meta["hash"]
        if held != meta["hash"]:
            raise ValueError(f"{run} holds sweep {held}, the parts {meta['hash']}: another sweep")
        have = records_by_unit(load_records(path)) if path.exists() else {}
        check_record_hashes([r for rs in have.values() for r in rs], meta["hash"], path)
        _merge_meta(run, meta)
        done = {k for k, rs in have.items() if len(rs) == per_unit}
        added: list[dict[str, Any]] = []
        n = 0
        for k, rs in units.items():
            if k not in done:
                added.extend(rs)
                done.add(k)
                n += 1
        if added:
            kept = [r for k, rs in have.items() if len(rs) == per_unit for r in rs]
            text = "".join(json.dumps(r) + "\n" for r in kept + added)
            atomic_write_text(path, text)
    return n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="verb", required=True)
    a = sub.add_parser("save", help="write RUN's complete Garnet blocks into PARTS")
    a.add_argument("run", type=Path)
    a.add_argument("parts", type=Path)
    a.add_argument("--block", type=int, default=10, help="Garnets a part (default 10)")
    b = sub.add_parser("restore", help="add PARTS' units that RUN lacks to RUN")
    b.add_argument("parts", type=Path)
    b.add_argument("run", type=Path)
    args = p.parse_args(argv)
    try:
        if args.verb == "save":
            if args.block < 1:
                raise ValueError(f"--block must be a positive number of Garnets, got {args.block}")
            names = save(args.run, args.parts, args.block)
            print(f"{len(names)} new parts in {args.parts}" + "".join(f"\n  {n}" for n in names))
        else:
            n = restore(args.parts, args.run)
            print(f"{n} units added to {args.run / RESULTS}")
    except (ValueError, OSError, SweepLocked) as err:
        print(f"sweep_parts: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
