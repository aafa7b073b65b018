"""``scripts/import_records.py``: a transfer sweep's records reused by the paper sweep."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lfd_torch.experiments import Sweep
from lfd_torch.experiments.runner import run_sweep
from tests.script_loader import load_script, record_rows

ROOT = Path(__file__).resolve().parents[2]


def _script():
    return load_script("import_records")


_rows = record_rows


BASE = {
    "algorithms": ("Classif", "SCIRL"),
    "h_grid": (5,),
    "n_garnets": 1,
    "n_datasets": 2,
    "steps": 10,
    "boost_steps": 3,
    "shared_data": True,
}


@pytest.mark.integration
def test_imported_units_are_the_ones_the_target_would_compute(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    script = _script()
    src = tmp_path / "transfer"
    run_sweep(Sweep(figures=(7, 8), transfer=True, **BASE), src, workers=1, progress=False)
    before = (src / "sweep.json").read_bytes(), (src / "results.jsonl").read_bytes()
    target = Sweep(figures=(7, 8, 9), **BASE)
    capsys.readouterr()
    assert script.import_records(src, tmp_path / "paper", target) == 4  # figures 7, 8 x 2
    assert "warning" not in capsys.readouterr().err  # made with this environment's versions
    assert ((src / "sweep.json").read_bytes(), (src / "results.jsonl").read_bytes()) == before
    assert script.import_records(src, tmp_path / "paper", target) == 0  # already there
    store = run_sweep(target, tmp_path / "paper", workers=1, progress=False)  # figure 9 only
    fresh = run_sweep(target, tmp_path / "fresh", workers=1, progress=False)
    assert _rows(store.path) == _rows(fresh.path)
    meta = json.loads((tmp_path / "paper" / "sweep.json").read_text())
    assert meta["hash"] == target.config_hash()


def test_another_protocol_is_refused(tmp_path: Path) -> None:
    script = _script()
    src = tmp_path / "transfer"
    src.mkdir()
    sweep = Sweep(figures=(7,), transfer=True, **BASE)
    (src / "sweep.json").write_text(
        json.dumps({"hash": sweep.config_hash(), "sweep": sweep.to_json(), "commits": []})
    )
    (src / "results.jsonl").write_text("")
    other = Sweep(figures=(7, 8), **{**BASE, "steps": 11})
    with pytest.raises(ValueError, match="differs from the target in steps"):
        script.import_records(src, tmp_path / "paper", other)
    with pytest.raises(ValueError, match="not all among the target's"):
        script.import_records(src, tmp_path / "paper", Sweep(figures=(8,), **BASE))
    assert not (tmp_path / "paper").exists()


@pytest.mark.integration
def test_records_of_unknown_library_versions_are_imported_with_a_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    script = _script()
    src = tmp_path / "transfer"
    run_sweep(Sweep(figures=(7,), transfer=True, **BASE), src, workers=1, progress=False)
    meta = json.loads((src / "sweep.json").read_text())
    del meta["environments"]  # as sweeps written before the versions were recorded
    (src / "sweep.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert script.import_records(src, tmp_path / "paper", Sweep(figures=(7,), **BASE)) == 2
    err = capsys.readouterr().err
    assert "does not name" in err and "check_records" in err


def test_refusals_are_one_line_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A target that holds another sweep, a source that is not a sweep folder: exit 2, one
    line, no traceback."""
    from lfd_torch.experiments.runner import ResultStore

    script = _script()
    src = tmp_path / "src"
    ResultStore(src, Sweep(figures=(7,), **BASE))  # an empty sweep folder
    (src / "results.jsonl").write_text("")
    ResultStore(tmp_path / "other", Sweep(figures=(7,), **{**BASE, "steps": 11}))
    flags = ["--figure", "7", "--h-grid", "5", "--n-garnets", "1", "--n-datasets", "2"]
    flags += ["--steps", "10", "--boost-steps", "3", "--shared-data", "--algorithms"]
    flags += ["Classif,SCIRL", "--boost-depth", "6"]
    for source, target, said in (
        (src, tmp_path / "other", "holds a different sweep"),
        (tmp_path / "none", tmp_path / "t", "not a sweep folder"),
    ):
        assert script.main([str(source), *flags, "--out", str(target)]) == 2
        err = capsys.readouterr().err
        assert said in err and len(err.strip().splitlines()) == 1, err
