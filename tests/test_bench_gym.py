"""scripts/bench_gym.py on a tiny setting: one record per method, the same transitions for every
method, the normalised score of the stored returns, the report files, and resuming."""

from __future__ import annotations

import gzip
import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from lfd_torch.data import Transitions, sample_env

ROOT = Path(__file__).resolve().parents[1]
EXPERT_RETURN, RANDOM_RETURN = 60.0, 22.0


def load_script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_gym", ROOT / "scripts" / "bench_gym.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_gym"] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


bench = load_script()


@pytest.fixture(scope="module")
def experts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A hand-made CartPole expert (the balancing controller), 3 episodes of 60 steps, and its
    experts.json."""
    import gymnasium as gym

    root = tmp_path_factory.mktemp("experts")
    env = gym.make("CartPole-v1")

    def controller(o: Any, rng: np.random.Generator) -> int:
        return int(3 * o[2] + o[3] + 0.1 * o[0] + 0.3 * o[1] > 0)

    sample_env(env, controller, n_trajectories=3, horizon=60, rng=0).save(root / "CartPole-v1.npz")
    refs = {"expert_return_mean": EXPERT_RETURN, "random_return_mean": RANDOM_RETURN}
    (root / "experts.json").write_text(json.dumps({"CartPole-v1": refs}))
    return root


def argv(experts: Path, out: Path, *extra: str) -> list[str]:
    methods = ["classif", "rcal", *(["bc"] if bench.bc_available() else [])]
    return [
        "--experts-dir", str(experts), "--out", str(out), "--tasks", "CartPole-v1",
        "--n-episodes", "1", "--seeds", "0", "--methods", *methods,
        "--lfd-flags", "--steps 5 --nonexpert-trajectories 10", "--bc-batches", "5",
        "--eval-episodes", "2", *extra,
    ]  # fmt: skip


def read(out: Path) -> list[dict[str, Any]]:
    with gzip.open(out / "gym.jsonl.gz", "rt") as f:
        return [json.loads(line) for line in f]


def test_bench_gym_records_report_and_resume(
    experts: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bench"
    assert bench.main(argv(experts, out)) == 0
    rows = read(out)
    methods = ["classif", "rcal", *(["bc"] if bench.bc_available() else [])]
    assert sorted(r["method"] for r in rows) == sorted(methods)  # one row per method
    data = Transitions.load(experts / "CartPole-v1.npz")
    (episode,) = rows[0]["episodes"]
    n_rows = int((data.trajectory_ids == episode).sum())
    for r in rows:
        assert (r["task"], r["setting"], r["seed"]) == ("CartPole-v1", "1", 0)
        # every method saw exactly the selected episode: same ids, count and hash
        assert r["episodes"] == [episode] and r["n_transitions"] == n_rows
        assert r["seen_sha256"] == r["data_sha256"] == rows[0]["data_sha256"]
        assert len(r["eval_returns"]) == 2 and r["eval_seed"] == 1_000_000
        assert r["return_mean"] == pytest.approx(np.mean(r["eval_returns"]))
        expected = (r["return_mean"] - RANDOM_RETURN) / (EXPERT_RETURN - RANDOM_RETURN)
        assert r["normalized_score"] == pytest.approx(expected)
    for r in rows:
        if r["method"] in ("classif", "rcal"):
            assert r["lfd_config"]["steps"] == 5 and r["lfd_config"]["score"] == "mlp"
        else:
            assert r["bc_batches"] == 5
    rcal = next(r for r in rows if r["method"] == "rcal")
    assert rcal["n_nonexpert"] > 0  # D_NE sampled by the random policy
    md = (out / "gym.md").read_text()
    assert "| CartPole-v1 | 1 |" in md and "scripts/bench_gym.py" in md and "CPU cores" in md
    assert (out / "gym.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert printed.count("CartPole-v1 N=1 seed=0") == len(methods)

    # resuming: nothing is run again, nothing is appended
    assert bench.main(argv(experts, out)) == 0
    assert len(read(out)) == len(rows)
    assert capsys.readouterr().out.count("done, skipped") == len(methods)

    # the same key under other flags is refused, not mixed in
    assert bench.main([*argv(experts, out), "--eval-episodes", "3"]) == 2
    assert len(read(out)) == len(rows)

    # the records hold the settings the task's defaults gave; records run before those
    # defaults changed are refused, not mixed in
    from lfd_torch import train
    from lfd_torch.envs import reference

    cfg = train.parse_config(["--env", "CartPole-v1", "--score", "mlp"])
    stored = (train.mlp_activation(cfg), train.normalizes_obs(cfg))
    for r in rows:
        if r["method"] != "bc":
            assert (r["lfd_config"]["activation"], r["lfd_config"]["normalize_obs"]) == stored
    other = {"CartPole-v1": {"activation": "elu", "normalize_obs": not stored[1]}}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(reference, "MLP_TASK_DEFAULTS", other)
        assert bench.main(argv(experts, out)) == 2
        assert f"activation, normalize_obs = {stored}" in capsys.readouterr().err
    assert len(read(out)) == len(rows)

    # RCAL's own steps: the rate the run used is recorded, and records made at another rate
    # (or before the rate had its own default: they took lr in both phases) are refused
    rcal = next(r for r in rows if r["method"] == "rcal")
    assert rcal["lfd_config"]["rcal_lr"] == pytest.approx(1e-3)
    assert bench.stored_rcal_lr(rcal) == pytest.approx(1e-3)
    legacy = {**rcal, "lfd_config": {**rcal["lfd_config"], "rcal_lr": None}}
    assert bench.stored_rcal_lr(legacy) == rcal["lfd_config"]["lr"] == pytest.approx(1e-2)
    assert bench.stored_rcal_lr(next(r for r in rows if r["method"] == "classif")) is None
    # a linear score's subgradient takes lr (its step scale) in both phases: no rate of its own,
    # as train.rcal_lr says for such a run, so its records resume
    linear = {**rcal, "lfd_config": {**legacy["lfd_config"], "optimizer": "subgradient", "lr": 3.0}}
    assert bench.stored_rcal_lr(linear) is None
    assert train.rcal_lr(train.parse_config(["--score", "linear", "--algo", "rcal"])) is None
    bench.write_records(out / "gym.jsonl.gz", [legacy if r is rcal else r for r in rows])
    assert bench.main(argv(experts, out)) == 2
    assert "RCAL's own steps at 0.01; these flags give 0.001" in capsys.readouterr().err
    bench.write_records(out / "gym.jsonl.gz", rows)

    # --report-only rebuilds the report from the records alone
    (out / "gym.md").unlink()
    assert bench.main(["--out", str(out), "--report-only"]) == 0
    assert (out / "gym.md").read_text() == md


def test_selection_is_a_function_of_seed_and_n(experts: Path) -> None:
    data = Transitions.load(experts / "CartPole-v1.npz")
    one = bench.select(data, bench.Setting.parse("1"), 3)
    assert one.episodes == bench.select(data, bench.Setting.parse("1"), 3).episodes
    assert one.sha256 == bench.select(data, bench.Setting.parse("1"), 3).sha256
    two = bench.select(data, bench.Setting(2), 0)
    assert len(set(two.episodes)) == 2
    # 1/20: the N=1 episode of the seed, rows arange(len) % 20 == 0
    sub = bench.select(data, bench.Setting.parse("1/20"), 3)
    assert sub.episodes == one.episodes
    rows = np.flatnonzero(data.trajectory_ids.numpy() == one.episodes[0])
    kept = rows[np.arange(len(rows)) % 20 == 0]
    assert np.array_equal(sub.data.states.numpy(), data.states.numpy()[kept])
    assert bench.Setting.parse("1/20").label == "1/20" and bench.Setting.parse("1/20").x == 0.05
    with pytest.raises(bench.BenchError):
        bench.select(data, bench.Setting(4), 0)  # the file has 3 episodes


def synthetic(method: str, seed: int, score: float, sha: str = "d", **extra: Any) -> dict[str, Any]:
    """A record with what the report reads (no learner run)."""
    return {
        "task": "CartPole-v1", "setting": "1", "n_episodes": 1, "every": 1, "seed": seed,
        "method": method, "normalized_score": score, "data_sha256": sha, "train_seconds": 1.0,
        "n_transitions": 10, "return_mean": 100.0 * score, "command": f"python bench {method}",
        "hardware": "h", "versions": {"torch": "t"}, "expert_return_mean": 500.0,
        "random_return_mean": 20.0, "protocol": {"eval_episodes": 2, "bc_batch_size": 32},
        "bc_batches": 5,
        "lfd_config": {"activation": "tanh", "normalize_obs": False}, **extra,
    }  # fmt: skip


def test_paired_differences_match_a_hand_computation() -> None:
    rcal = [0.9, 0.8, 1.0, 0.7, 0.6]
    bc = [0.8, 0.9, 0.7, 0.7, 0.5]
    rows = [synthetic("rcal", i, s) for i, s in enumerate(rcal)]
    rows += [synthetic("bc", i, s) for i, s in enumerate(bc)]
    rows.append(synthetic("rcal", 9, 1.0))  # no BC record of seed 9: left out of the pairs
    got = bench.paired(rows, "rcal", "bc")[("CartPole-v1", "1")]
    # differences 0.1, -0.1, 0.3, 0, 0.1: mean 0.08, sample std sqrt(0.022), t(0.975, 4) = 2.7764
    assert got["mean"] == pytest.approx(0.08)
    assert got["half_width"] == pytest.approx(2.776445 * np.sqrt(0.022) / np.sqrt(5), rel=1e-5)
    assert (got["seeds"], got["at_least"]) == (5, 4)


def test_paired_refuses_records_of_different_transitions() -> None:
    rows = [synthetic("rcal", 0, 0.9, sha="a"), synthetic("bc", 0, 0.8, sha="b")]
    with pytest.raises(bench.BenchError, match="different transitions"):
        bench.paired(rows, "rcal", "bc")


def test_paired_refuses_two_records_of_one_key_and_a_nan_score() -> None:
    twice = [synthetic("rcal", 0, 0.9), synthetic("rcal", 0, 0.8), synthetic("bc", 0, 0.8)]
    with pytest.raises(bench.BenchError, match="two records"):
        bench.paired(twice, "rcal", "bc")
    with pytest.raises(bench.BenchError, match="normalised score nan"):
        bench.paired([synthetic("rcal", 0, float("nan")), synthetic("bc", 0, 0.8)], "rcal", "bc")


def test_pool_reports_two_folders_as_one_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first, second, out = tmp_path / "seeds0", tmp_path / "seeds1", tmp_path / "pooled"
    for folder, seed, (r, b) in ((first, 0, (0.875, 0.625)), (second, 1, (0.625, 0.875))):
        folder.mkdir()
        bench.write_records(
            folder / "gym.jsonl.gz", [synthetic("rcal", seed, r), synthetic("bc", seed, b)]
        )
    out.mkdir()
    argv = ["--report-only", "--out", str(out), "--pool", str(first), str(second)]
    assert bench.main(argv) == 0
    table = (out / "gym.md").read_text()
    # differences +0.25, -0.25 (exact in binary): mean 0; sample std 0.25 sqrt(2), so the
    # half-width is t(0.975, 1) * 0.25 = 12.706 * 0.25 = 3.177
    assert "| CartPole-v1 | 1 | +0.000 ± 3.177 (1/2) |" in table
    assert "Pooled into this table by:" in table
    assert not (out / "gym.jsonl.gz").exists()  # the pooled folders keep the records
    # a folder pooled twice: the same records, read once
    assert bench.main([*argv, str(first)]) == 0
    assert "| CartPole-v1 | 1 | +0.000 ± 3.177 (1/2) |" in (out / "gym.md").read_text()
    capsys.readouterr()

    def refused(args: list[str], message: str) -> None:
        assert bench.main(args) == 2
        assert message in capsys.readouterr().err

    # another protocol, or other reference returns, in one pool
    other = tmp_path / "other"
    other.mkdir()
    wider = synthetic("rcal", 2, 0.5, protocol={"eval_episodes": 50, "bc_batch_size": 32})
    bench.write_records(other / "gym.jsonl.gz", [wider])
    refused([*argv, str(other)], "CartPole-v1 rcal records ran under other settings")
    bench.write_records(other / "gym.jsonl.gz", [synthetic("rcal", 2, 0.5, expert_return_mean=9.0)])
    refused([*argv, str(other)], "CartPole-v1 rcal records ran under other settings")
    # --pool needs --report-only and a named --out (the default holds the benchmark's table)
    refused(["--out", str(out), "--pool", str(first)], "add --report-only")
    refused(["--report-only", "--pool", str(first)], "name the folder")
    # the same key twice with different numbers
    bench.write_records(second / "gym.jsonl.gz", [synthetic("rcal", 0, 0.5)])
    refused(argv, "CartPole-v1 N=1 seed=0 rcal is already a different record")


@pytest.mark.parametrize(
    "flags",
    ["--demo-every 20", "--demo-episodes 2", "--seed 3", "--algo tree", "--eval-episodes 5"],
)
def test_lfd_flags_cannot_change_what_the_benchmark_fixes(flags: str) -> None:
    import argparse

    args = argparse.Namespace(lfd_flags=flags, eval_episodes=2)
    with pytest.raises(bench.BenchError, match="leave --env, --demos"):
        bench.lfd_config("CartPole-v1", "demos.npz", "rcal", 0, args)
    bench.lfd_config(
        "CartPole-v1",
        "demos.npz",
        "rcal",
        0,
        argparse.Namespace(lfd_flags="--lam 0.1", eval_episodes=2),
    )


def test_lfd_flags_that_do_not_split_are_one_bench_error() -> None:
    import argparse

    args = argparse.Namespace(lfd_flags="--lam '0.1", eval_episodes=2)
    with pytest.raises(bench.BenchError, match="No closing quotation"):
        bench.lfd_config("CartPole-v1", "demos.npz", "rcal", 0, args)
