"""The code still gives the committed runs' numbers (same seed, same numbers).

One unit of figure 8 (no model: the sampled |J*Q|, CSI's regression head, LSPI and LSTD-mu on
data, every path that episodic masking touches) of the first paper run
(``docs/figures/paper-v1``), one of the transfer figure (``docs/figures/transfer``: the
corrected preset's lines and both transfer scores), one of the value head's transfer run
(``docs/figures/transfer-value``), and one of the corrected paper run
(``docs/figures/paper/parts``), are recomputed with ``run_unit`` and compared field by field
with their records (all but seconds).

Where the records name the library versions and CPU they were made with (``sweep.json``'s
``environments``) and this is one of them, every field must be equal. Elsewhere the CPU rounds
differently (its vector units sum in another order): every field of a line that no tree fits
on floating-point targets must agree to ``ROUNDING`` (2e-15 is what another CPU gave on these
units), and the lines whose trees are fitted on the criterion's gradient or on CSI's regression
targets (boosted RCAL, and CSI whose step 1 or regression tree it is) are not compared, since a
split that wins by the last digit flips (``tree_fitted``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from lfd_torch.experiments.aggregate import load_records
from lfd_torch.experiments.runner import Unit, numeric_environment, run_unit
from tests.script_loader import load_script

ROOT = Path(__file__).resolve().parents[2]
ROUNDING = 1e-12


def tree_fitted(algo: str) -> bool:
    """A line whose output passes through a regression tree fitted on floating-point targets:
    boosted RCAL (trees on the criterion's gradient) and every CSI line (boosted RCAL's score,
    or a regression tree on its J*Q targets without the model)."""
    return algo == "RCAL" or algo.startswith("RCAL+") or algo.startswith("CSI")


def _check_records():
    return load_script("check_records")


def test_tree_fitted_names_the_lines_that_boost_or_regress() -> None:
    assert all(map(tree_fitted, ["RCAL", "CSI", "CSI+state-only", "CSI-linear+state-only"]))
    assert not any(map(tree_fitted, ["RCAL-linear", "Classif", "Tree", "SCIRL", "Proj", "MMP"]))


@pytest.mark.integration
@pytest.mark.parametrize(
    ("folder", "unit", "lines"),
    [
        ("paper-v1", (8, 3, 2), 9),
        ("transfer", (8, 2, 4), 11),
        ("transfer-value", (7, 3, 1), 4),
        ("paper/parts", (7, 0, 0), 11),
    ],
    ids=["paper-v1", "transfer", "transfer-value", "paper"],
)
def test_a_committed_unit_recomputes(folder: str, unit: tuple, lines: int) -> None:
    runs = ROOT / "docs" / "figures" / folder
    meta = json.loads((runs / "sweep.json").read_text())
    sweep = _check_records()._sweep(meta)  # also checks the stored hash
    files = sorted(runs.glob("fig*-g*.jsonl.gz")) or [runs / "results.jsonl.gz"]
    stored = [
        r
        for path in files
        for r in load_records(path)
        if (r["figure"], r["garnet"], r["dataset"]) == unit
    ]
    assert len(stored) == lines * 6  # the learners x six H_E
    new = {(r["algo"], r["H_E"]): r for r in run_unit(sweep, Unit(*unit), meta["hash"])}
    assert len(new) == len(stored)
    same_platform = numeric_environment() in meta.get("environments", [])
    compared = 0
    for old in stored:
        mine = new[(old["algo"], old["H_E"])]
        assert set(mine) == set(old), old["algo"]
        if not same_platform and tree_fitted(old["algo"]):
            continue
        for key, value in old.items():
            if key == "seconds":
                continue
            if same_platform or not isinstance(value, float):
                assert mine[key] == value, (old["algo"], old["H_E"], key)
            else:
                assert math.isclose(mine[key], value, rel_tol=0, abs_tol=ROUNDING), (
                    old["algo"],
                    old["H_E"],
                    key,
                    mine[key] - value,
                )
            compared += 1
    assert compared >= len(stored)  # at least one field a record


@pytest.mark.parametrize("folder", ["paper-v1", "paper"])
def test_a_committed_report_is_what_its_records_compute(folder: str, tmp_path: Path) -> None:
    """``summary.csv`` and ``claims.md`` of a committed run are what ``summarize`` and
    ``check_claims`` make of its records now (never edited by hand). A run kept in parts
    reports its complete figures, those with all ten parts (``parts/README.md``): a figure
    whose last part lands without a rewrite of the report fails here."""
    from collections import defaultdict

    from lfd_torch.experiments import aggregate as A

    runs = ROOT / "docs" / "figures" / folder
    by_figure: dict[str, list[Path]] = defaultdict(list)
    for path in sorted((runs / "parts").glob("fig*-g*.jsonl.gz")):
        by_figure[path.name.split("-")[0]].append(path)
    files = [p for parts in by_figure.values() if len(parts) == 10 for p in parts]
    files = files or [runs / "results.jsonl.gz"]
    rows = A.summarize([r for path in files for r in load_records(path)])
    summary = A.write_summary_csv(rows, tmp_path / "summary.csv")
    claims = A.write_claims_md(A.check_claims(rows), tmp_path / "claims.md", A.coverage(rows))
    assert summary.read_text() == (runs / "summary.csv").read_text()
    assert claims.read_text() == (runs / "claims.md").read_text()
