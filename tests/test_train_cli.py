"""`python -m lfd_torch.train`: run directories, TensorBoard tags, determinism, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import Garnet, make_garnet
from lfd_torch import train
from lfd_torch.data import sample_env, sample_mdp

FAST = [
    "--steps",
    "20",
    "--no-progress",
    "--expert-horizon",
    "10",
    "--nonexpert-trajectories",
    "50",
]


def test_default_job_by_subprocess_writes_a_complete_run_directory(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "lfd_torch.train", "--out", str(out), *FAST],
        capture_output=True,
        text=True,
        check=True,
    )
    last = proc.stdout.strip().splitlines()[-1]
    assert last.startswith("rcal on lfd/Garnet-v0") and "T=" in last
    files = {p.name for p in out.iterdir()}
    assert {"config.json", "metrics.json", "policy.npy", "mdp.npz", "score.pt"} <= files
    config = json.loads((out / "config.json").read_text())
    assert config["algo"] == "rcal" and config["lam"] == 0.1 and config["known_dynamics"] is True
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"T", "train_accuracy", "seconds"} <= set(metrics)
    assert 0 <= metrics["T"] <= 1
    policy = np.load(out / "policy.npy", allow_pickle=False)
    assert policy.shape == (100, 5)
    np.testing.assert_allclose(policy.sum(1), 1.0)
    state = torch.load(out / "score.pt", weights_only=True)
    assert state["theta"].shape == (100, 5)
    garnet = Garnet.load(out / "mdp.npz")
    assert torch.equal(garnet.mdp.next_states, make_garnet(2, seed=0).mdp.next_states)
    # TensorBoard tags
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(out))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"loss/total", "loss/margin", "loss/constraint", "train/expert_accuracy", "eval/T"} <= (
        tags
    )
    assert not list(tmp_path.glob(".run.*")), "the temporary directory must be gone"


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = train.main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def test_same_seed_same_numbers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for name in ("a", "b"):
        assert _run(["--out", str(tmp_path / name), *FAST], capsys)[0] == 0
    t = [json.loads((tmp_path / n / "metrics.json").read_text())["T"] for n in ("a", "b")]
    assert t[0] == t[1]
    assert np.array_equal(np.load(tmp_path / "a/policy.npy"), np.load(tmp_path / "b/policy.npy"))
    _run(["--out", str(tmp_path / "c"), "--seed", "1", *FAST], capsys)
    assert not np.array_equal(
        np.load(tmp_path / "a/policy.npy"), np.load(tmp_path / "c/policy.npy")
    )


@pytest.mark.parametrize(
    "extra",
    [
        ["--algo", "classif"],
        ["--algo", "tree"],
        ["--algo", "rcal", "--no-known-dynamics", "--features", "rbf"],
        ["--algo", "rcal", "--score", "mlp", "--features", "coords", "--optimizer", "adam"],
    ],
)
def test_algorithms_and_settings_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str]
) -> None:
    rc, out, err = _run(["--out", str(tmp_path / "r"), *FAST, *extra], capsys)
    assert rc == 0, err
    assert "T=" in out.strip().splitlines()[-1]


def _write_demos(path: Path, garnet: Garnet) -> None:
    sample_mdp(garnet.mdp, garnet.expert_policy, n_trajectories=3, horizon=10, rng=0).save(path)


def test_own_demonstrations_on_a_garnet(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    demos = tmp_path / "demos.npz"
    _write_demos(demos, make_garnet(2, seed=0))
    rc, out, err = _run(["--demos", str(demos), "--out", str(tmp_path / "r"), *FAST], capsys)
    assert rc == 0, err and "T=" in out


def test_own_demonstrations_on_an_env_without_a_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import gymnasium as gym

    env = gym.make("FrozenLake-v1", is_slippery=False)
    # the README's demonstrator: the shortest path to the goal of the 4x4 map
    path = {0: 1, 4: 1, 8: 2, 9: 2, 10: 1, 14: 2}  # down, down, right, right, down, right
    demos = sample_env(
        env, lambda obs, rng: path.get(int(obs), 2), n_trajectories=5, horizon=20, rng=0
    )
    demos.save(tmp_path / "fl.npz")
    rc, out, err = _run(
        [
            "--env",
            "FrozenLake-v1",
            "--env-kwargs",
            '{"is_slippery": false}',
            "--demos",
            str(tmp_path / "fl.npz"),
            "--algo",
            "classif",
            "--eval-episodes",
            "3",
            "--out",
            str(tmp_path / "r"),
            *FAST,
        ],
        capsys,
    )
    assert rc == 0, err
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert "return_mean" in metrics and "T" not in metrics
    assert metrics["return_mean"] == 1.0  # the imitated path reaches the goal every time
    assert "return=" in out and "(d=" not in out  # no Garnet size for another env
    rc, _, err = _run(
        ["--env", "FrozenLake-v1", "--env-kwargs", "[1]", "--demos", str(tmp_path / "fl.npz")],
        capsys,
    )
    assert rc == 2 and "--env-kwargs must be a JSON object" in err


def _object_npz(path: Path) -> None:
    np.savez(
        path,
        states=np.array([object()], dtype=object),
        actions=np.zeros(1, dtype=np.int64),
        next_states=np.zeros(1, dtype=np.int64),
        trajectory_ids=np.zeros(1, dtype=np.int64),
        steps=np.zeros(1, dtype=np.int64),
    )


def _mismatched_npz(path: Path) -> None:
    # the format's keys, with lengths that disagree
    np.savez(
        path,
        states=np.zeros(3, dtype=np.int64),
        actions=np.zeros(2, dtype=np.int64),
        next_states=np.zeros(3, dtype=np.int64),
        trajectory_ids=np.zeros(3, dtype=np.int64),
        steps=np.zeros(3, dtype=np.int64),
    )


def _out_of_range_npz(path: Path) -> None:
    np.savez(
        path,
        states=np.array([0, 1000]),
        actions=np.zeros(2, dtype=np.int64),
        next_states=np.zeros(2, dtype=np.int64),
        trajectory_ids=np.zeros(2, dtype=np.int64),
        steps=np.arange(2),
    )


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p.write_text("not a zip"), "not an .npz"),
        (_object_npz, "pickle"),
        (_mismatched_npz, "length"),
        (_out_of_range_npz, "states"),
    ],
)
def test_bad_demonstrations_exit_2_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make, message: str
) -> None:
    bad = tmp_path / "bad.npz"
    make(bad)
    rc, _, err = _run(["--demos", str(bad), "--out", str(tmp_path / "r"), *FAST], capsys)
    assert rc == 2
    assert err.startswith("error: --demos") and message in err
    assert "Traceback" not in err
    assert not (tmp_path / "r").exists() and not list(tmp_path.glob(".r.*"))


def test_existing_output_directory_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "r").mkdir()
    rc, _, err = _run(["--out", str(tmp_path / "r"), *FAST], capsys)
    assert rc == 2 and "already exists" in err


def test_every_config_field_is_a_flag_with_help() -> None:
    text = train.build_parser().format_help()
    for name in train.TrainConfig.__dataclass_fields__:
        assert "--" + name.replace("_", "-") in text
    assert "--no-known-dynamics" in text
