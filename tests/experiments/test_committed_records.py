"""The code still gives the committed paper run's numbers (same seed, same numbers).

One unit of figure 8 (no model: the sampled |J*Q|, CSI's regression head, LSPI and LSTD-mu on
data, every path that episodic masking touches) is recomputed with ``run_unit`` and compared
field by field with its records in ``docs/figures/paper-v1/results.jsonl.gz`` (all but seconds).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lfd_torch.experiments.aggregate import load_records
from lfd_torch.experiments.runner import Unit, run_unit

PAPER = Path(__file__).resolve().parents[2] / "docs" / "figures" / "paper-v1"


@pytest.mark.integration
def test_a_committed_unit_recomputes_exactly() -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "check_records", PAPER.parents[2] / "scripts" / "check_records.py"
    )
    assert spec is not None and spec.loader is not None
    check_records = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check_records)
    meta = json.loads((PAPER / "sweep.json").read_text())
    sweep = check_records._sweep(meta)  # also checks the stored hash
    stored = [
        r
        for r in load_records(PAPER / "results.jsonl.gz")
        if (r["figure"], r["garnet"], r["dataset"]) == (8, 3, 2)
    ]
    assert len(stored) == 9 * 6  # nine learners x six H_E
    new = {(r["algo"], r["H_E"]): r for r in run_unit(sweep, Unit(8, 3, 2), meta["hash"])}
    assert len(new) == len(stored)
    for old in stored:
        mine = new[(old["algo"], old["H_E"])]
        for key, value in old.items():
            if key != "seconds":
                assert mine[key] == value, (old["algo"], old["H_E"], key)
