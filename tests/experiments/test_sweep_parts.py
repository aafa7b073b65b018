"""``scripts/sweep_parts.py``: a sweep saved as Garnet-block parts and resumed from them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lfd_torch.experiments import Sweep
from lfd_torch.experiments.runner import run_sweep
from tests.script_loader import load_script, record_rows

ROOT = Path(__file__).resolve().parents[2]


def _script():
    return load_script("sweep_parts")


_rows = record_rows


SWEEP = Sweep(
    figures=(7,),
    algorithms=("Classif", "SCIRL"),
    h_grid=(5,),
    n_garnets=3,
    n_datasets=2,
    steps=10,
    boost_steps=3,
    shared_data=True,
)


@pytest.mark.integration
def test_parts_resume_a_sweep_to_the_numbers_of_a_fresh_one(tmp_path: Path) -> None:
    script = _script()
    run = tmp_path / "run"
    store = run_sweep(SWEEP, run, workers=1, progress=False)
    # cut the last unit (Garnet 2, data set 1): its block is not complete
    lines = store.path.read_text().splitlines(keepends=True)
    store.path.write_text("".join(lines[:-2]))
    parts = tmp_path / "parts"
    assert script.save(run, parts, block=2) == ["fig7-g000-001.jsonl.gz"]
    assert script.save(run, parts, block=2) == []  # written once
    first = (parts / "fig7-g000-001.jsonl.gz").read_bytes()
    run_sweep(SWEEP, run, workers=1, progress=False)  # completes Garnet 2
    assert script.save(run, parts, block=2) == ["fig7-g002-002.jsonl.gz"]
    assert (parts / "fig7-g000-001.jsonl.gz").read_bytes() == first
    meta = json.loads((parts / "sweep.json").read_text())  # which environment made each part
    assert meta["made_in"] == {"fig7-g000-001.jsonl.gz": 0, "fig7-g002-002.jsonl.gz": 0}
    assert (
        meta["environments"][0] == json.loads((run / "sweep.json").read_text())["environments"][-1]
    )

    # another machine: the parts restored, the sweep resumes with nothing left to run
    other = tmp_path / "other"
    assert script.restore(parts, other) == 6
    assert script.restore(parts, other) == 0
    for folder in (parts, other):  # the versions that made the records travel with them
        meta = json.loads((folder / "sweep.json").read_text())
        assert meta["environments"] == json.loads((run / "sweep.json").read_text())["environments"]
    resumed = run_sweep(SWEEP, other, workers=1, progress=False)
    assert _rows(resumed.path) == _rows(store.path)
    # a part of Garnets 0-1 only: the runner computes Garnet 2 to the same numbers
    (parts / "fig7-g002-002.jsonl.gz").unlink()
    partial = tmp_path / "partial"
    assert script.restore(parts, partial) == 4
    assert _rows(run_sweep(SWEEP, partial, workers=1, progress=False).path) == _rows(store.path)


def test_another_sweeps_folder_is_refused_with_one_line(tmp_path: Path, capsys) -> None:
    script = _script()
    for name, sweep in (("a", SWEEP), ("b", Sweep(**{**SWEEP.to_json(), "steps": 11}))):
        (tmp_path / name).mkdir()
        meta = {"hash": sweep.config_hash(), "sweep": sweep.to_json(), "commits": []}
        (tmp_path / name / "sweep.json").write_text(json.dumps(meta))
    assert script.main(["restore", str(tmp_path / "a"), str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "another sweep" in err
    assert script.main(["save", str(tmp_path / "a"), str(tmp_path / "p"), "--block", "0"]) == 2
    assert "--block" in capsys.readouterr().err
    assert script.main(["save", str(tmp_path / "none"), str(tmp_path / "p")]) == 2
    assert not (tmp_path / "p").exists()


def _fake_unit(meta_hash: str, garnet: int, dataset: int) -> list[dict]:
    return [
        {
            "figure": 7, "garnet": garnet, "dataset": dataset, "algo": algo, "H_E": 5,
            "T": 0.5, "config_hash": meta_hash, "seconds": 0.0,
        }
        for algo in SWEEP.algorithms
    ]  # fmt: skip


def test_restore_checks_every_part_and_the_run_before_writing(tmp_path: Path) -> None:
    import gzip

    script = _script()
    h = SWEEP.config_hash()
    meta = {"hash": h, "sweep": SWEEP.to_json(), "commits": []}
    parts = tmp_path / "parts"
    parts.mkdir()
    (parts / "sweep.json").write_text(json.dumps(meta))
    good = "".join(json.dumps(r) + "\n" for q in (0, 1) for r in _fake_unit(h, 0, q))
    (parts / "fig7-g000-000.jsonl.gz").write_bytes(gzip.compress(good.encode(), mtime=0))
    # a run holding a record of another sweep: refused, nothing written there
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.jsonl").write_text(json.dumps(_fake_unit("ffff", 1, 0)[0]) + "\n")
    with pytest.raises(ValueError, match="a record of sweep ffff"):
        script.restore(parts, run)
    assert not (run / "sweep.json").exists()
    # a damaged part: one line naming it, before the run is touched
    blob = gzip.compress(good.encode(), mtime=0)
    (parts / "fig7-g001-001.jsonl.gz").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(ValueError, match="fig7-g001-001.jsonl.gz: not a whole gzipped"):
        script.restore(parts, tmp_path / "fresh")
    assert not (tmp_path / "fresh" / "sweep.json").exists()
    (parts / "fig7-g001-001.jsonl.gz").unlink()
    assert script.restore(parts, tmp_path / "fresh") == 2
    # save refuses a part that the run's records no longer match
    lines = (tmp_path / "fresh" / "results.jsonl").read_text().splitlines()
    changed = json.loads(lines[0])
    changed["T"] = 0.25
    (tmp_path / "fresh" / "results.jsonl").write_text(
        "\n".join([json.dumps(changed), *lines[1:]]) + "\n"
    )
    with pytest.raises(ValueError, match="differs from"):
        script.save(tmp_path / "fresh", parts, block=1)
