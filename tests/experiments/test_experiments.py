"""The sweep runner: records, resumption after a kill, refusal of a different sweep, Ray."""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lfd_torch.experiments import Sweep, SweepMismatch, run_sweep
from lfd_torch.experiments.__main__ import main

TINY = Sweep(
    figures=(7,),
    algorithms=("Classif", "Tree", "SCIRL"),
    h_grid=(5,),
    n_garnets=2,
    n_datasets=2,
    steps=20,
    boost_steps=5,
)


def records(path: Path) -> list[dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    for r in rows:
        r.pop("seconds")  # wall time is the only field allowed to differ between runs
    return sorted(rows, key=lambda r: (r["figure"], r["garnet"], r["dataset"], r["H_E"], r["algo"]))


def test_records_one_per_algorithm_h_and_unit(tmp_path: Path) -> None:
    store = run_sweep(TINY, tmp_path, workers=1, progress=False)
    rows = records(store.path)
    assert len(rows) == 2 * 2 * 1 * 3
    assert {r["algo"] for r in rows} == {"Classif", "Tree", "SCIRL"}
    assert all(0 <= r["T"] <= 1.5 and r["config_hash"] == TINY.config_hash() for r in rows)
    assert all(r["T_policy"] is not None for r in rows if r["algo"] == "SCIRL")
    # rerunning does nothing: every unit is done
    again = run_sweep(TINY, tmp_path, workers=1, progress=False)
    assert records(again.path) == rows


@pytest.mark.integration
def test_same_arguments_same_numbers_and_parallel_equals_serial(tmp_path: Path) -> None:
    a = run_sweep(TINY, tmp_path / "a", workers=1, progress=False)
    b = run_sweep(TINY, tmp_path / "b", workers=2, progress=False)
    assert records(a.path) == records(b.path)


def test_a_different_sweep_is_refused_unless_forced(tmp_path: Path) -> None:
    run_sweep(TINY, tmp_path, workers=1, progress=False)
    other = Sweep(
        **{**TINY.to_json(), "figures": (7,), "h_grid": (10,), "algorithms": ("Classif",)}
    )
    with pytest.raises(SweepMismatch, match="different sweep"):
        run_sweep(other, tmp_path, workers=1, progress=False)
    store = run_sweep(other, tmp_path, workers=1, progress=False, force=True)
    assert {r["H_E"] for r in records(store.path)} == {10}
    assert (
        main(
            [
                "--figure",
                "7",
                "--algorithms",
                "Classif",
                "--h-grid",
                "5",
                "--n-garnets",
                "1",
                "--n-datasets",
                "1",
                "--out",
                str(tmp_path),
                "--no-report",
                "--no-progress",
            ]
        )
        == 2
    )


@pytest.mark.integration
def test_a_killed_sweep_resumes_to_the_uninterrupted_result(tmp_path: Path) -> None:
    sweep = Sweep(
        **{
            **TINY.to_json(),
            "n_garnets": 3,
            "figures": (7,),
            "h_grid": (5,),
            "algorithms": ("Classif", "Tree", "SCIRL"),
        }
    )
    out = tmp_path / "killed"
    code = (
        "import json; from pathlib import Path; from lfd_torch.experiments import Sweep, run_sweep;"
        f"run_sweep(Sweep(**json.loads({json.dumps(sweep.to_json())!r})), Path({str(out)!r}),"
        " workers=2, progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    results = out / "results.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline:  # kill the whole pool once the first unit is in
        if results.exists() and results.read_text().count("\n") >= 3:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = results.read_text().count("\n")
    assert 3 <= partial < 3 * 6, "the kill must land mid-sweep"
    resumed = run_sweep(sweep, out, workers=2, progress=False)
    clean = run_sweep(sweep, tmp_path / "clean", workers=1, progress=False)
    assert records(resumed.path) == records(clean.path)
    assert len(records(resumed.path)) == 3 * 2 * 3


def test_a_truncated_last_line_is_dropped_with_its_unit(tmp_path: Path) -> None:
    store = run_sweep(TINY, tmp_path, workers=1, progress=False)
    full = records(store.path)
    text = store.path.read_text()
    store.path.write_text(text[: len(text) - 40])  # a kill in the middle of the last write
    again = run_sweep(TINY, tmp_path, workers=1, progress=False)
    assert records(again.path) == full


@pytest.mark.integration
def test_ray_backend_gives_the_local_records(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[ray]')")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = run_sweep(TINY, tmp_path / "ray", backend="ray", progress=False)
    finally:
        ray.shutdown()
    local = run_sweep(TINY, tmp_path / "local", workers=1, progress=False)
    assert records(remote.path) == records(local.path)


def test_quick_preset_cli_end_to_end(tmp_path: Path) -> None:
    rc = main(
        [
            "--preset",
            "quick",
            "--figure",
            "7",
            "--algorithms",
            "Classif,Tree",
            "--n-garnets",
            "1",
            "--n-datasets",
            "2",
            "--h-grid",
            "5,10",
            "--out",
            str(tmp_path),
            "--no-progress",
            "--workers",
            "1",
            "--no-report",
        ]
    )
    assert rc == 0
    assert len(records(tmp_path / "results.jsonl")) == 1 * 2 * 2 * 2


def test_report_writes_summary_figures_claims_and_tensorboard(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from lfd_torch.experiments.aggregate import write_all

    sweep = Sweep(**{**TINY.to_json(), "h_grid": (5, 10)})
    store = run_sweep(sweep, tmp_path, workers=1, progress=False)
    paths = write_all(store.path, tmp_path)
    assert {"summary", "claims", "fig7", "tensorboard"} <= set(paths)
    acc = EventAccumulator(str(tmp_path / "tensorboard" / "fig7" / "SCIRL"))
    acc.Reload()
    points = acc.Scalars("eval/T")
    assert [p.step for p in points] == [5, 10]
    rows = records(store.path)
    mean_5 = np.mean([r["T"] for r in rows if r["algo"] == "SCIRL" and r["H_E"] == 5])
    assert points[0].value == pytest.approx(mean_5, rel=1e-6)


@pytest.mark.parametrize("figure", [7, 8])  # with the model and without
@pytest.mark.parametrize(
    ("base_algo", "user", "fitter"),
    [("RCAL", "CSI", "BoostedRCALTrainer"), ("Classif", "RCAL-linear", "ClassifTrainer")],
)
def test_a_learner_reusing_a_fit_of_its_unit_equals_one_fitting_its_own(
    figure: int, base_algo: str, user: str, fitter: str, monkeypatch
) -> None:
    """In a unit CSI takes the score function of the RCAL run on the same data (SPEC section
    8) and linear RCAL the Classif run it starts from: the shared fit runs once per data set,
    and the records must be those of a learner that runs it itself, with seconds that count
    the fit it reused."""
    import lfd_torch.trainers as trainers
    from lfd_torch.experiments.runner import Unit, run_unit

    fits = []
    cls = getattr(trainers, fitter)
    original = cls._begin  # every fit starts there: Trainer.fit and the batched fit_many
    monkeypatch.setattr(
        cls, "_begin", lambda self, *a, **k: fits.append(type(self)) or original(self, *a, **k)
    )
    base = {**TINY.to_json(), "figures": (figure,), "h_grid": (5, 10), "boost_steps": 8}
    both = run_unit(Sweep(**{**base, "algorithms": (base_algo, user)}), Unit(figure, 0, 1), "x")
    assert fits.count(cls) == 2  # one shared fit per H_E, not two
    alone = run_unit(Sweep(**{**base, "algorithms": (user,)}), Unit(figure, 0, 1), "x")
    reused = [r for r in both if r["algo"] == user]
    assert len(reused) == len(alone) == 2
    for r, a in zip(reused, alone, strict=True):
        assert (r["T"], r["T_policy"], r["H_E"]) == (a["T"], a["T_policy"], a["H_E"])
    for h in (5, 10):
        first = next(r for r in both if r["algo"] == base_algo and r["H_E"] == h)
        second = next(r for r in reused if r["H_E"] == h)
        assert second["seconds"] > first["seconds"]
        if user == "CSI" and figure == 7:  # Theorem 2: J*'s optimal policy is RCAL's own
            assert second["T"] == pytest.approx(first["T"], abs=1e-9)


def test_a_resumed_sweep_records_its_code_and_warns_when_it_changed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """sweep.json lists the code versions that wrote the records; resuming with other code
    is allowed (same arguments) but said on stderr."""
    from lfd_torch.experiments.runner import ResultStore, code_version

    ResultStore(tmp_path, TINY)
    meta = json.loads((tmp_path / "sweep.json").read_text())
    assert meta["commits"] == [code_version()]
    ResultStore(tmp_path, TINY)
    assert "warning" not in capsys.readouterr().err
    meta["commits"] = ["0123456789ab"]
    (tmp_path / "sweep.json").write_text(json.dumps(meta))
    ResultStore(tmp_path, TINY)
    assert "holds records of code 0123456789ab" in capsys.readouterr().err
    commits = json.loads((tmp_path / "sweep.json").read_text())["commits"]
    assert commits == ["0123456789ab", code_version()]


@pytest.mark.integration
def test_check_records_script_recomputes_units(tmp_path: Path) -> None:
    """scripts/check_records.py: a stored unit recomputes to the same records (exit 0); an
    edited record is caught (exit 1); a unit not run is exit 2."""
    run_sweep(TINY, tmp_path, workers=1, progress=False)
    script = [sys.executable, "scripts/check_records.py", str(tmp_path)]
    root = Path(__file__).resolve().parents[2]
    ok = subprocess.run([*script, "--unit", "7,1,0"], cwd=root, capture_output=True, text=True)
    assert ok.returncode == 0 and "the same" in ok.stdout, ok.stderr
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    rows = [json.loads(line) for line in lines]
    target = next(r for r in rows if (r["garnet"], r["dataset"]) == (1, 0))
    target["T"] += 1e-9
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    bad = subprocess.run([*script, "--unit", "7,1,0"], cwd=root, capture_output=True, text=True)
    assert bad.returncode == 1 and "1 differences" in bad.stdout
    # --tol accepts the 1e-9 change and no larger one; a gzipped folder is read as well
    near = [*script, "--unit", "7,1,0", "--tol"]
    ok = subprocess.run([*near, "2e-9"], cwd=root, capture_output=True, text=True)
    assert ok.returncode == 0 and "the same" in ok.stdout, ok.stderr
    bad = subprocess.run([*near, "5e-10"], cwd=root, capture_output=True, text=True)
    assert bad.returncode == 1 and "1 differences" in bad.stdout
    raw = (tmp_path / "results.jsonl").read_bytes()
    (tmp_path / "results.jsonl.gz").write_bytes(gzip.compress(raw))
    (tmp_path / "results.jsonl").unlink()
    bad = subprocess.run([*script, "--unit", "7,1,0"], cwd=root, capture_output=True, text=True)
    assert bad.returncode == 1 and "1 differences" in bad.stdout
    gone = subprocess.run([*script, "--unit", "7,9,0"], cwd=root, capture_output=True, text=True)
    assert gone.returncode == 2


@pytest.mark.parametrize(
    ("make_sweep", "unit", "message"),
    [
        (False, "7,1,0", "sweep.json: no such file; give a sweep's output directory"),
        (True, "7,1", "--unit '7,1': expected FIGURE,GARNET,DATASET"),
    ],
)
def test_check_records_refuses_bad_input_in_one_line(
    tmp_path: Path, make_sweep: bool, unit: str, message: str
) -> None:
    """A folder that is not a sweep's, or a malformed --unit: exit 2, one line, no traceback."""
    if make_sweep:
        (tmp_path / "sweep.json").write_text(
            json.dumps({"sweep": dataclasses.asdict(TINY), "hash": TINY.config_hash()})
        )
    root = Path(__file__).resolve().parents[2]
    script = [sys.executable, "scripts/check_records.py", str(tmp_path), "--unit", unit]
    res = subprocess.run(script, cwd=root, capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_report_only_counts_the_records_it_reports(tmp_path: Path, capsys) -> None:
    """``--report-only`` reads the records once: the count it prints is the report's (a running
    sweep may append while it works), and an empty file is an error, not an empty report."""
    (tmp_path / "results.jsonl").write_text("")
    assert main(["--preset", "quick", "--report-only", "--out", str(tmp_path)]) == 2
    assert "no records" in capsys.readouterr().err
    recs = [
        {
            "figure": 7,
            "algo": a,
            "H_E": 5,
            "garnet": p,
            "dataset": q,
            "T": 0.1 * (p + q + 1),
            "seconds": 1.0,
        }
        for a in ("Classif", "SCIRL")
        for p in range(2)
        for q in range(3)
    ]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert main(["--preset", "quick", "--report-only", "--out", str(tmp_path)]) == 0
    assert f"report of {len(recs)} records" in capsys.readouterr().out
    assert "fig 7: 2 Garnets x 3 data sets (12 runs)" in (tmp_path / "claims.md").read_text()


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_log_progress_lines_and_eta_hand_computed() -> None:
    import io

    from lfd_torch.experiments.runner import LogProgress

    clock, out = _Clock(), io.StringIO()
    bar = LogProgress(5000, 335, interval=60.0, stream=out, clock=clock)
    for _ in range(17):  # 17 units in 59.5 s: under the interval, nothing written
        clock.t += 3.5
        bar.update()
    assert out.getvalue() == ""
    clock.t += 150.5  # the 18th unit at 210 s: 11.666... s a unit, 4647 left -> 54,215 s
    bar.update()
    assert out.getvalue() == (
        "units 353/5000 (7.1%) | 18 this run in 0:03:30, 11.7 s a unit | ETA 15:03:35\n"
    )
    bar.close()  # the closing line repeats the state
    assert out.getvalue().splitlines()[-1].startswith("units 353/5000")


def test_log_progress_quiet_when_nothing_ran_and_refuses_bad_interval() -> None:
    import io

    from lfd_torch.experiments.runner import LogProgress

    out = io.StringIO()
    LogProgress(10, 10, stream=out).close()  # a resumed sweep with nothing left to do
    assert out.getvalue() == ""
    with pytest.raises(ValueError, match="interval must be > 0"):
        LogProgress(10, 0, interval=0)


def test_a_sweep_logging_to_a_file_writes_plain_progress_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sweep = Sweep(**{**TINY.to_json(), "algorithms": ("Classif",), "n_garnets": 1})
    run_sweep(sweep, tmp_path, workers=1)  # progress=None; pytest's stderr is not a terminal
    err = capsys.readouterr().err
    assert "\r" not in err
    assert err.splitlines()[-1].startswith("units 2/2 (100.0%) | 2 this run in ")


def test_the_paper_v1_preset_keeps_the_hash_of_the_committed_paper_run() -> None:
    """A change to ``Sweep`` that moved this hash would make the committed records unresumable."""
    from lfd_torch.experiments import PRESETS

    meta = json.loads((Path(__file__).parents[2] / "docs/figures/paper-v1/sweep.json").read_text())
    paper = Sweep(**PRESETS["paper-v1"])
    assert paper.to_json() == meta["sweep"]
    assert paper.config_hash() == meta["hash"]
    from lfd_torch.experiments.__main__ import build_parser, sweep_from_args

    assert sweep_from_args(build_parser().parse_args(["--preset", "paper-v1"])) == paper
    flagged = sweep_from_args(build_parser().parse_args(["--preset", "paper-v1", "--shared-data"]))
    assert flagged.shared_data and flagged.config_hash() != meta["hash"]
    deeper = sweep_from_args(
        build_parser().parse_args(["--preset", "paper-v1", "--boost-depth", "10"])
    )
    assert deeper.boost_depth == 10 and deeper.config_hash() != meta["hash"]
    with pytest.raises(ValueError, match="boost_depth must be 'auto' or >= 1"):
        Sweep(boost_depth=0).validate()


def test_the_paper_preset_is_the_corrected_protocol() -> None:
    """Shared data sets, the depth rule (8 at d=2, 12 at d=3), the state-only CSI lines after
    the paper's nine algorithms; its own hash."""
    from lfd_torch.experiments import PRESETS
    from lfd_torch.experiments.figures import ALGORITHMS, FIGURES, resolved_boost_depth
    from lfd_torch.experiments.runner import Unit, unit_config

    paper = Sweep(**PRESETS["paper"])
    assert paper.shared_data and paper.boost_depth == "auto"
    assert paper.algorithms[: len(ALGORITHMS)] == ALGORITHMS
    assert paper.config_hash() != Sweep(**PRESETS["paper-v1"]).config_hash()
    assert [resolved_boost_depth(paper, FIGURES[f]) for f in (6, 7)] == [12, 8]
    assert unit_config(paper, Unit(6, 0, 0), "RCAL", 50).boost_depth == 12
    from lfd_torch.experiments.__main__ import build_parser, sweep_from_args

    args = build_parser().parse_args(["--preset", "paper-v1", "--boost-depth", "auto"])
    assert sweep_from_args(args).boost_depth == "auto"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--boost-depth", "deep"])


def test_shared_data_gives_the_figures_of_one_d_the_same_data_sets(tmp_path: Path) -> None:
    base = {
        **TINY.to_json(),
        "figures": (7, 8),
        "algorithms": ("Classif", "Tree"),
        "n_garnets": 1,
        "n_datasets": 1,
    }
    shared = Sweep(**{**base, "shared_data": True})
    assert shared.config_hash() != Sweep(**base).config_hash()
    for sweep, out in ((shared, tmp_path / "shared"), (Sweep(**base), tmp_path / "own")):
        rows = records(run_sweep(sweep, out, workers=1, progress=False).path)
        by_fig = {
            f: [(r["algo"], r["seed"], r["T"]) for r in rows if r["figure"] == f] for f in (7, 8)
        }
        # Classif and Tree do not use the model, the only difference between figures 7 and 8:
        # on the same data they give the same policy, on their own data another one
        if sweep.shared_data:
            assert by_fig[7] == by_fig[8]
        else:
            assert all(a[1] != b[1] and a[2] != b[2] for a, b in zip(*by_fig.values(), strict=True))


# SPEC section 8, typed out: figure -> (dynamics known, basis); Tree always on coordinates
SPEC_SETTINGS = {7: (True, "TabularFeatures"), 8: (False, "TabularFeatures")}
SPEC_SETTINGS |= {9: (True, "RBFFeatures"), 10: (False, "RBFFeatures")}


@pytest.mark.parametrize("figure", sorted(SPEC_SETTINGS))
def test_each_figure_gives_its_learners_the_specs_setting(
    figure: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Spy on the learners a unit builds: the model reaches them only in the known-dynamics
    settings, the basis is the setting's (the coordinates for Tree), CSI's head is J* with the
    model and a regression tree without it, RCAL is boosted and RCAL-linear is not."""
    import lfd_torch.train as train
    from lfd_torch.experiments.figures import FIGURES
    from lfd_torch.experiments.runner import Unit, run_unit

    assert (FIGURES[6].d, FIGURES[6].known_dynamics, FIGURES[6].basis) == (3, True, "tabular")
    seen: list[dict] = []
    make_trainer, make_features, tree_input = (
        train.make_trainer,
        train.make_features,
        train._tree_input,
    )

    def features_spy(*args, **kwargs):
        out = make_features(*args, **kwargs)
        seen[-1]["features"].add(type(out).__name__)
        return out

    def tree_input_spy(*args, **kwargs):
        out = tree_input(*args, **kwargs)
        seen[-1]["features"].add(type(out).__name__)
        return out

    def trainer_spy(cfg, problem, logger, step1=None):
        seen.append({"cfg": cfg, "features": set()})
        trainer = make_trainer(cfg, problem, logger, step1=step1)
        begin, row = trainer._begin, seen[-1]  # every fit starts there (fit, fit_many)

        def begin_spy(batch, mdp, evaluate):
            row["model"] = mdp is not None
            return begin(batch, mdp, evaluate)

        trainer._begin = begin_spy
        return trainer

    monkeypatch.setattr(train, "make_trainer", trainer_spy)
    monkeypatch.setattr(train, "make_features", features_spy)
    monkeypatch.setattr(train, "_tree_input", tree_input_spy)
    sweep = Sweep(figures=(figure,), h_grid=(5,), n_garnets=1, n_datasets=1, steps=5)
    sweep = Sweep(**{**sweep.to_json(), "boost_steps": 3, "solver_iterations": 2, "boost_depth": 9})
    records = run_unit(sweep, Unit(figure, 0, 0), sweep.config_hash())
    known, basis = SPEC_SETTINGS[figure]
    assert [r["algo"] for r in records] == list(sweep.algorithms)
    by_algo = dict(zip(sweep.algorithms, seen, strict=True))
    for name, row in by_algo.items():
        cfg = row["cfg"]
        assert row["model"] is known, name
        if name == "Tree":
            assert row["features"] == {"CoordinateFeatures"}, name
        elif name not in ("RCAL", "CSI"):  # boosted RCAL's trees split on coordinates
            assert basis in row["features"], (name, row["features"])
        assert (cfg.score == "boosted") is (name in ("RCAL", "CSI")), name
        assert cfg.boost_depth == 9, name  # the sweep's depth reaches boosted RCAL
    assert by_algo["CSI"]["cfg"].csi_head == ("exact" if known else "tree")


def test_a_transfer_sweep_runs_garnet_by_garnet_through_its_figures() -> None:
    """A transfer sweep stopped at any point covers the same Garnets in both settings."""
    from lfd_torch.experiments.runner import Unit, units_of

    base = {**TINY.to_json(), "figures": (8, 7), "n_garnets": 2, "n_datasets": 2}
    keys = [u.key for u in units_of(Sweep(**{**base, "transfer": True}))]
    assert keys == [(f, p, q) for p in (0, 1) for f in (7, 8) for q in (0, 1)]
    plain = [u.key for u in units_of(Sweep(**base))]
    assert plain == [(f, p, q) for f in (7, 8) for p in (0, 1) for q in (0, 1)]
    assert Unit(7, 0, 0).key == (7, 0, 0)


def test_a_resumed_sweep_records_its_library_versions_and_cpu_and_warns_when_they_changed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """sweep.json lists the numpy, scipy, scikit-learn and torch versions and the CPU that wrote
    the records (scikit-learn's releases break tree ties differently, CPUs round differently);
    a change is said."""
    from importlib.metadata import version

    from lfd_torch.experiments.runner import ResultStore, cpu_name

    ResultStore(tmp_path, TINY)
    meta = json.loads((tmp_path / "sweep.json").read_text())
    libraries = ("numpy", "scipy", "scikit-learn", "torch")
    assert meta["environments"] == [{**{n: version(n) for n in libraries}, "cpu": cpu_name()}]
    ResultStore(tmp_path, TINY)
    assert "warning" not in capsys.readouterr().err
    old = {**meta["environments"][0], "scikit-learn": "1.8.0"}
    meta["environments"] = [old]
    (tmp_path / "sweep.json").write_text(json.dumps(meta))
    ResultStore(tmp_path, TINY)
    err = capsys.readouterr().err
    assert "scikit-learn 1.8.0" in err and f"scikit-learn {version('scikit-learn')}" in err
    environments = json.loads((tmp_path / "sweep.json").read_text())["environments"]
    assert environments[0] == old and len(environments) == 2


def test_cpu_name_reads_proc_cpuinfo() -> None:
    from lfd_torch.experiments.runner import cpu_name

    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    name = cpu_name()
    if "cpu family" in text:
        family = next(
            v
            for k, _, v in (ln.partition(":") for ln in text.splitlines())
            if k.strip() == "cpu family"
        ).strip()
        assert f"family {family} model " in name
    assert name


def test_records_without_their_sweep_file_or_of_another_sweep_are_refused(
    tmp_path: Path,
) -> None:
    """A results.jsonl with no sweep.json, one with records of another hash, or only a
    results.jsonl.gz: one line, nothing rewritten; --force starts over where it may."""
    from lfd_torch.experiments.runner import CorruptResults, ResultStore

    ResultStore(tmp_path / "a", TINY)
    record = {"figure": 7, "garnet": 0, "dataset": 0, "config_hash": "0123456789abcdef"}
    (tmp_path / "a" / "results.jsonl").write_text(json.dumps(record) + "\n")
    with pytest.raises(CorruptResults, match="a record of sweep 0123456789abcdef"):
        ResultStore(tmp_path / "a", TINY)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "results.jsonl").write_text(json.dumps(record) + "\n")
    with pytest.raises(CorruptResults, match="but no sweep.json"):
        ResultStore(tmp_path / "b", TINY)
    assert (tmp_path / "b" / "results.jsonl").read_text() == json.dumps(record) + "\n"
    assert ResultStore(tmp_path / "b", TINY, force=True).done == set()
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "results.jsonl.gz").write_bytes(b"")
    with pytest.raises(CorruptResults, match="gunzip it"):
        ResultStore(tmp_path / "c", TINY)


def test_force_on_the_same_sweep_keeps_what_made_its_records(tmp_path: Path) -> None:
    from lfd_torch.experiments.runner import ResultStore, code_version

    ResultStore(tmp_path, TINY)
    meta = json.loads((tmp_path / "sweep.json").read_text())
    meta["commits"] = ["0123456789ab"]
    (tmp_path / "sweep.json").write_text(json.dumps(meta))
    ResultStore(tmp_path, TINY, force=True)
    commits = json.loads((tmp_path / "sweep.json").read_text())["commits"]
    assert commits == ["0123456789ab", code_version()]


@pytest.mark.parametrize(
    ("meta", "records", "message"),
    [
        ("good", '{"figure": 7, "garnet": 0\n{"x": 1}\n', "corrupt record"),
        ("bad hash", "", "is not its sweep's"),
        ("good", "", "no records there"),
    ],
)
def test_check_records_says_bad_records_in_one_line_with_exit_2(
    tmp_path: Path, meta: str, records: str, message: str
) -> None:
    """Exit 1 means a unit differs: a corrupt records file or sweep.json is exit 2."""
    digest = TINY.config_hash() if meta == "good" else "0000000000000000"
    (tmp_path / "sweep.json").write_text(
        json.dumps({"sweep": dataclasses.asdict(TINY), "hash": digest})
    )
    if records:
        (tmp_path / "results.jsonl").write_text(records)
    root = Path(__file__).resolve().parents[2]
    script = [sys.executable, "scripts/check_records.py", str(tmp_path), "--unit", "7,0,0"]
    res = subprocess.run(script, cwd=root, capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_check_records_takes_a_recomputed_nan_as_the_same() -> None:
    import importlib.util

    root = Path(__file__).resolve().parents[2]
    spec = importlib.util.spec_from_file_location("cr", root / "scripts" / "check_records.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    nan = float("nan")
    assert module._same(nan, nan, 0.0) and not module._same(nan, 0.5, 0.1)
    assert not module._same(0.5, nan, 0.1) and module._same(0.5, 0.5 + 1e-13, 1e-12)


def test_code_from_two_checkouts_is_named_mixed(monkeypatch: pytest.MonkeyPatch) -> None:
    from lfd_torch.experiments import runner

    roots = runner.package_roots()
    assert len(set(roots.values())) == 1  # a checkout (or an install) gives one folder
    assert not runner.code_version().endswith("+mixed")
    monkeypatch.setattr(
        runner, "package_roots", lambda: {**roots, "lfd_torch.envs": Path("/elsewhere")}
    )
    assert runner.code_version().endswith("+mixed")
