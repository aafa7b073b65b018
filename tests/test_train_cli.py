"""`python -m lfd_torch.train`: run directories, TensorBoard tags, determinism, bad input."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lfd_torch import train
from lfd_torch.data import ALL_FIELDS, Transitions, sample_env, sample_mdp
from lfd_torch.envs import Garnet, make_garnet
from lfd_torch.evaluation import normalized_error, normalized_error_of_reward
from lfd_torch.features import TabularFeatures
from lfd_torch.scores import LinearScore

FAST = [
    "--steps",
    "20",
    "--no-progress",
    "--expert-horizon",
    "10",
    "--nonexpert-trajectories",
    "50",
]


@pytest.mark.integration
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
    assert rc == 0, err
    assert "T=" in out.strip().splitlines()[-1]
    # README: on the Garnet `--demos` replaces D_E only, D_NE is still sampled
    problem = train.make_problem(train.parse_config(["--demos", str(demos), *FAST]))
    given = Transitions.load(demos)
    assert len(problem.expert) == 3 * 10
    for name in ALL_FIELDS:
        assert torch.equal(getattr(problem.expert, name), getattr(given, name)), name
    # D_R = D_E followed by L_NE = 50 random trajectories of H_NE = 5 (the default) transitions
    n_e, n_ne = len(given), 50 * 5
    assert len(problem.transitions) == n_e + n_ne
    for name in ALL_FIELDS:
        assert torch.equal(getattr(problem.transitions, name)[:n_e], getattr(given, name)), name
    nonexpert_ids = problem.transitions.trajectory_ids[n_e:]
    assert torch.unique(nonexpert_ids).numel() == 50
    assert set(nonexpert_ids.tolist()).isdisjoint(given.trajectory_ids.tolist())
    assert torch.equal(problem.transitions.steps[n_e:], torch.arange(5).repeat(50))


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
    # CSI there learns a reward table (no reward model for DQN): config.json says DQN did not
    # run, and fed back it trains the same run
    flags = ["--env", "FrozenLake-v1", "--env-kwargs", '{"is_slippery": false}']
    flags += ["--demos", str(tmp_path / "fl.npz"), "--algo", "csi", "--eval-episodes", "3"]
    rc, _, err = _run([*flags, "--out", str(tmp_path / "csi"), *FAST], capsys)
    assert rc == 0, err
    config = json.loads((tmp_path / "csi" / "config.json").read_text())
    assert (config["reoptimise"], config["rl_steps"]) == (False, None)
    again = train.run(train.TrainConfig(**{**config, "out": str(tmp_path / "csi2")}))
    first = json.loads((tmp_path / "csi" / "metrics.json").read_text())
    assert again["return_mean"] == first["return_mean"] and "reward_return_mean" not in first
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


# ------------------------------------------------------------------ run directories, checked
# A second method for the paper's criterion, in numpy: dense transition matrices, exact policy
# evaluation by a linear solve, policy iteration for Q*; V_E = max_a Q*_{R_E}(., a) and
# T = mean_s |V_E - V_pi| / mean_s |V_E| (SPEC section 6).
def _dense(mdp) -> tuple[np.ndarray, np.ndarray, float]:
    nxt, probs = mdp.next_states.numpy(), mdp.probs.numpy()
    n_s, n_a, _ = nxt.shape
    p = np.zeros((n_s, n_a, n_s))
    for b in range(nxt.shape[-1]):
        np.add.at(p, (*np.indices((n_s, n_a)), nxt[..., b]), probs[..., b])
    return p, mdp.reward.numpy(), float(mdp.gamma)


def _np_value(p: np.ndarray, r: np.ndarray, gamma: float, pi: np.ndarray) -> np.ndarray:
    p_pi, r_pi = np.einsum("sa,sat->st", pi, p), (pi * r).sum(1)
    return np.linalg.solve(np.eye(len(r)) - gamma * p_pi, r_pi)


def _np_greedy(q: np.ndarray) -> np.ndarray:
    """Uniform over ``{a : Q(s, a) >= max Q(s, .) - 1e-9 (1 + max |Q|)}`` (SPEC section 5)."""
    mask = q >= q.max(1, keepdims=True) - 1e-9 * (1 + np.abs(q).max())
    return mask / mask.sum(1, keepdims=True)


def _np_q_star(p: np.ndarray, r: np.ndarray, gamma: float) -> np.ndarray:
    pi = np.full(r.shape, 1.0 / r.shape[1])
    for _ in range(100):
        q = r + gamma * p @ _np_value(p, r, gamma, pi)
        new = np.eye(r.shape[1])[q.argmax(1)]
        if np.array_equal(new, pi):
            return q
        pi = new
    raise AssertionError("policy iteration did not converge")


def _np_t(garnet: Garnet, pi: np.ndarray) -> float:
    p, r, gamma = _dense(garnet.mdp)
    v_e = _np_q_star(p, r, gamma).max(1)
    return float(np.abs(v_e - _np_value(p, r, gamma, pi)).mean() / np.abs(v_e).mean())


def test_irl_run_writes_a_reward_whose_T_is_its_criterion(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r"
    rc, stdout, err = _run(
        ["--algo", "proj", "--solver-iterations", "3", "--out", str(out), *FAST], capsys
    )
    assert rc == 0, err
    assert "T=" in stdout and "T_mixture=" in stdout
    files = {f.name for f in out.iterdir()}
    assert {"config.json", "metrics.json", "policy.npy", "reward.npy", "mdp.npz"} <= files
    assert "score.pt" not in files  # README: Proj / MWAL / MMP have no score function
    metrics = json.loads((out / "metrics.json").read_text())
    garnet = Garnet.load(out / "mdp.npz")
    reward = np.load(out / "reward.npy", allow_pickle=False)
    assert reward.shape == (100, 5) and np.isfinite(reward).all()
    # T of an IRL run: the reward re-optimised exactly on the true model, its greedy policy scored
    t = float(normalized_error_of_reward(garnet.mdp, torch.from_numpy(reward)))
    assert metrics["T"] == pytest.approx(t, rel=1e-12, abs=1e-15)
    p, _, gamma = _dense(garnet.mdp)
    q = _np_q_star(p, reward, gamma)  # the second method
    assert metrics["T"] == pytest.approx(_np_t(garnet, _np_greedy(q)), rel=1e-9, abs=1e-12)
    # policy.npy is the state-wise average of the iterates: T_mixture_stationary scores it
    policy = np.load(out / "policy.npy", allow_pickle=False)
    np.testing.assert_allclose(policy.sum(1), 1.0)
    assert metrics["T_mixture_stationary"] == pytest.approx(
        float(normalized_error(garnet.mdp, torch.from_numpy(policy))), rel=1e-12, abs=1e-15
    )
    assert metrics["T_mixture_stationary"] == pytest.approx(
        _np_t(garnet, policy), rel=1e-9, abs=1e-12
    )
    # T_mixture scores the per-episode mixture of the iterates, which are not on disk: only a
    # range check is possible here (a convex combination of criteria, each finite and >= 0)
    assert np.isfinite(metrics["T_mixture"]) and 0 <= metrics["T_mixture"] <= 1.5
    assert metrics["solver_calls"] == 3  # README: --solver-iterations MDP solves


def test_linear_score_run_directory_is_consistent(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r"
    argv = ["--algo", "classif", "--seed", "3", "--out", str(out), *FAST]
    rc, _, err = _run(argv, capsys)
    assert rc == 0, err
    metrics = json.loads((out / "metrics.json").read_text())
    garnet = Garnet.load(out / "mdp.npz")
    policy = np.load(out / "policy.npy", allow_pickle=False)
    # T is the criterion of policy.npy on the saved Garnet, by the library and by numpy
    assert metrics["T"] == pytest.approx(
        float(normalized_error(garnet.mdp, torch.from_numpy(policy))), rel=1e-12, abs=1e-15
    )
    assert metrics["T"] == pytest.approx(_np_t(garnet, policy), rel=1e-9, abs=1e-12)
    # score.pt: a LinearScore on the tabular basis; policy.npy is uniform over its greedy set
    score = LinearScore(TabularFeatures(garnet.n_states), garnet.n_actions)
    score.load_state_dict(torch.load(out / "score.pt", weights_only=True))
    with torch.no_grad():
        table = score(torch.arange(garnet.n_states)).numpy()
    assert np.array_equal(policy, _np_greedy(table))
    # config.json: the flags passed, the defaults the run resolved (the run directory, the
    # subgradient's step scale 3, RCAL's lambda), every other field at its dataclass default
    config = json.loads((out / "config.json").read_text())
    expected = dataclasses.asdict(train.TrainConfig())
    expected.update(
        algo="classif",
        seed=3,
        out=str(out),
        lr=3.0,
        optimizer="subgradient",  # the linear score's default, written out
        weight_decay=0.0,
        lam=0.1,  # RCAL's lambda for a linear score, written out
        activation="relu",  # no task default for a linear score: written out
        normalize_obs=False,
        steps=20,
        no_progress=True,
        expert_horizon=10,
        nonexpert_trajectories=50,
    )
    assert config == expected
    # fed back, the resolved config trains the same policy
    again = train.run(train.TrainConfig(**{**config, "out": str(tmp_path / "again")}))
    assert again["T"] == metrics["T"]
    policy_again = np.load(tmp_path / "again" / "policy.npy", allow_pickle=False)
    assert np.array_equal(policy_again, policy)
    # train_accuracy: the probability that policy.npy picks the expert's action on D_E, with
    # D_E rebuilt from config.json alone
    expert = train.make_problem(train.TrainConfig(**config)).expert
    accuracy = policy[expert.states.numpy(), expert.actions.numpy()].mean()
    assert metrics["train_accuracy"] == pytest.approx(accuracy, rel=1e-12)


# ------------------------------------------------------------------ one-line errors
def _frozenlake_demos(path: Path) -> None:
    # one step of FrozenLake's 4x4 map (16 states, 4 actions), also valid for CartPole's actions
    Transitions.from_numpy(
        states=np.array([0, 4]),
        actions=np.array([1, 1]),
        next_states=np.array([4, 8]),
        trajectory_ids=np.zeros(2, dtype=np.int64),
        steps=np.arange(2),
    ).save(path)


_FL = ["--env", "FrozenLake-v1", "--env-kwargs", '{"is_slippery": false}']


@pytest.mark.parametrize(
    ("flags", "pattern"),
    [
        pytest.param(
            ["--device", "cuda"], r"^error: --device cuda: CUDA is not available", id="cuda"
        ),
        pytest.param(
            ["--algo", "csi", "--csi-head", "exact", "--no-known-dynamics"],
            r"^error: --csi-head exact needs the model",
            id="csi-head-exact-without-model",
        ),
        pytest.param(
            [*_FL, "--demos", "{demos}", "--features", "rbf"],
            r"^error: --features rbf needs state coordinates",
            id="rbf-without-coords",
        ),
        pytest.param(
            [*_FL, "--demos", "{demos}", "--features", "coords"],
            r"^error: --features coords needs state coordinates",
            id="coords-without-coords",
        ),
        pytest.param(
            ["--score", "mlp", "--hidden", "64,x"],
            r"^error: --hidden '64,x': expected widths",
            id="hidden-not-int",
        ),
        pytest.param(
            ["--score", "mlp", "--hidden", "0"],
            r"^error: --hidden '0': every width must be >= 1",
            id="hidden-zero",
        ),
        pytest.param(
            ["--threads", "-1"],
            r"^error: --threads -1: must be >= 0 \(0: torch's default\)",
            id="threads-negative",
        ),
        pytest.param(
            ["--env", "FrozenLake-v1"],
            r"^error: --env FrozenLake-v1 needs --demos",
            id="env-no-demos",
        ),
        pytest.param(
            ["--env", "FrozenLake-v1", "--env-kwargs", "{is_slippery", "--demos", "{demos}"],
            r"^error: --env-kwargs '\{is_slippery' is not JSON",
            id="env-kwargs-not-json",
        ),
        pytest.param(
            ["--env", "NoSuchEnv-v0", "--demos", "{demos}"],
            r"^error: --env NoSuchEnv-v0: cannot make it",
            id="unknown-env",
        ),
        pytest.param(
            ["--env", "Pendulum-v1", "--demos", "{demos}"],
            r"^error: --env Pendulum-v1: needs a Discrete action space",
            id="continuous-actions",
        ),
        pytest.param(
            ["--env", "CartPole-v1", "--demos", "{demos}"],
            r"^error: --demos \S+: integer states, but the env observes vectors of 4 floats",
            id="integer-demos-on-box",
        ),
        pytest.param(
            ["--demos", "{missing}"],
            r"^error: --demos \S+missing\.npz: no such file",
            id="no-demos",
        ),
    ],
)
def test_bad_flags_exit_2_in_one_line_and_write_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str], pattern: str
) -> None:
    if "--device" in flags and torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    demos = tmp_path / "demos.npz"
    _frozenlake_demos(demos)
    names = {"demos": str(demos), "missing": str(tmp_path / "missing.npz")}
    argv = [f.format(**names) if f.startswith("{") and f[1:-1] in names else f for f in flags]
    rc, stdout, err = _run(["--out", str(tmp_path / "r"), *argv, *FAST], capsys)
    assert rc == 2
    assert re.search(pattern, err), err
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and stdout == ""
    assert not (tmp_path / "r").exists()
    assert not list(tmp_path.glob(".r.*")), "the temporary directory must be gone"


@pytest.mark.parametrize("threads", [1, 3])
def test_a_run_uses_its_threads_and_gives_the_callers_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, threads: int
) -> None:
    seen: list[int] = []
    fit = train.fit_problem

    def spy(*args: object, **kwargs: object) -> object:
        seen.append(torch.get_num_threads())
        return fit(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(train, "fit_problem", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        cfg = train.parse_config(["--out", str(tmp_path / "r"), "--threads", str(threads), *FAST])
        train.run(cfg)
        assert seen == [threads]
        assert torch.get_num_threads() == 2
        saved = json.loads((tmp_path / "r" / "config.json").read_text())
        assert saved["threads"] == threads
    finally:
        torch.set_num_threads(before)


def test_config_json_names_the_defaults_a_csi_run_chose(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With the model CSI's head defaults to exact, without it to ridge; Adam's lr to 1e-2."""
    for flags, head in (([], "exact"), (["--no-known-dynamics"], "ridge")):
        out = tmp_path / head
        argv = ["--algo", "csi", "--csi-score", "classif", "--optimizer", "adam", *flags]
        rc, _, err = _run([*argv, "--out", str(out), *FAST], capsys)
        assert rc == 0, err
        config = json.loads((out / "config.json").read_text())
        assert (config["csi_head"], config["lr"], config["out"]) == (head, 1e-2, str(out))
        assert (config["reoptimise"], config["rl_steps"]) == (False, None)  # scored by its model


def test_an_objective_that_becomes_nan_is_one_line_and_leaves_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r"
    code = train.main(["--score", "mlp", "--lr", "1e6", "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "the objective became nan" in err and "lower the learning rate" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()
    assert not list(tmp_path.iterdir())
