"""The code still gives the committed runs' numbers (same seed, same numbers).

One unit of figure 8 (no model: the sampled |J*Q|, CSI's regression head, LSPI and LSTD-mu on
data, every path that episodic masking touches) of the first paper run
(``docs/figures/paper-v1``), and one of the transfer figure (``docs/figures/transfer``: the
corrected preset's lines and both transfer scores), and one of the value head's transfer run
(``docs/figures/transfer-value``), are recomputed with ``run_unit`` and compared
field by field with their records (all but seconds).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lfd_torch.experiments.aggregate import load_records
from lfd_torch.experiments.runner import Unit, run_unit

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.integration
@pytest.mark.parametrize(
    ("folder", "unit", "lines"),
    [
        ("paper-v1", (8, 3, 2), 9),
        ("transfer", (8, 2, 4), 11),
        ("transfer-value", (7, 3, 1), 4),
    ],
    ids=["paper-v1", "transfer", "transfer-value"],
)
def test_a_committed_unit_recomputes_exactly(folder: str, unit: tuple, lines: int) -> None:
    import importlib.util

    runs = ROOT / "docs" / "figures" / folder
    spec = importlib.util.spec_from_file_location(
        "check_records", ROOT / "scripts" / "check_records.py"
    )
    assert spec is not None and spec.loader is not None
    check_records = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check_records)
    meta = json.loads((runs / "sweep.json").read_text())
    sweep = check_records._sweep(meta)  # also checks the stored hash
    stored = [
        r
        for r in load_records(runs / "results.jsonl.gz")
        if (r["figure"], r["garnet"], r["dataset"]) == unit
    ]
    assert len(stored) == lines * 6  # the learners x six H_E
    new = {(r["algo"], r["H_E"]): r for r in run_unit(sweep, Unit(*unit), meta["hash"])}
    assert len(new) == len(stored)
    for old in stored:
        mine = new[(old["algo"], old["H_E"])]
        for key, value in old.items():
            if key != "seconds":
                assert mine[key] == value, (old["algo"], old["H_E"], key)
