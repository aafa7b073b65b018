"""`python -m lfd_torch.train --env ...` on a continuous Gymnasium task (SPEC section 10).

D_R = D_E ∪ D_NE with D_NE sampled from the env by the uniform random policy (or read from a
file), evaluation on held-out seeds with per-episode returns and the normalised score, and the
bad inputs that must end in one line and exit code 2 with nothing written.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

from lfd_torch import train
from lfd_torch.data import ALL_FIELDS, Transitions, sample_env
from lfd_torch.features import ObservationFeatures
from lfd_torch.scores import MLPScore
from tests.conftest import cartpole_demos


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return cartpole_demos(tmp_path_factory.mktemp("demos") / "cartpole.npz", horizon=60)


FAST = ["--env", "CartPole-v1", "--score", "mlp", "--steps", "30", "--no-progress"]


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = train.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_env_problem_samples_d_ne_with_the_random_policy(demos: Path) -> None:
    cfg = train.parse_config(["--demos", str(demos), *FAST, "--nonexpert-trajectories", "7"])
    problem = train.make_problem(cfg)
    given = Transitions.load(demos)
    n_e = len(given)
    for name in ALL_FIELDS:
        assert torch.equal(getattr(problem.transitions, name)[:n_e], getattr(given, name)), name
    d_ne = problem.transitions.select(torch.arange(n_e, len(problem.transitions)))
    assert d_ne.n_trajectories == 7 and int(d_ne.steps.max()) <= 4  # H_NE = 5 by default
    assert set(d_ne.trajectory_ids.tolist()).isdisjoint(given.trajectory_ids.tolist())
    # an independent rollout: reset each D_NE episode from its first state's seed is not
    # observable, but every D_NE transition must be a real CartPole step from its state
    env = gymnasium.make("CartPole-v1").unwrapped
    for i in range(len(d_ne)):
        env.state = d_ne.states[i].double().numpy()
        nxt, *_ = env.step(int(d_ne.actions[i]))
        np.testing.assert_allclose(nxt, d_ne.next_states[i].numpy(), rtol=1e-5, atol=1e-6)
    # same seed, same D_NE; another seed, another one
    again = train.make_problem(cfg).transitions
    assert torch.equal(again.states, problem.transitions.states)
    other = train.make_problem(
        train.parse_config(
            ["--demos", str(demos), *FAST, "--nonexpert-trajectories", "7", "--seed", "1"]
        )
    ).transitions
    assert not torch.equal(other.states[n_e:], problem.transitions.states[n_e:])


def test_nonexpert_demos_replace_the_sampled_d_ne(demos: Path, tmp_path: Path) -> None:
    env = gymnasium.make("CartPole-v1")
    d_ne = sample_env(env, lambda o, rng: int(rng.integers(2)), n_trajectories=3, horizon=4, rng=5)
    d_ne.save(tmp_path / "ne.npz")
    cfg = train.parse_config(
        ["--demos", str(demos), *FAST, "--nonexpert-demos", str(tmp_path / "ne.npz")]
    )
    problem = train.make_problem(cfg)
    n_e = len(Transitions.load(demos))
    assert torch.equal(problem.transitions.states[n_e:], d_ne.states)
    none = train.make_problem(
        train.parse_config(["--demos", str(demos), *FAST, "--nonexpert-trajectories", "0"])
    )
    assert len(none.transitions) == n_e


def test_env_run_directory_scores_on_held_out_seeds(demos: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    argv = ["--demos", str(demos), *FAST, "--out", str(out), "--eval-episodes", "3"]
    rc, stdout, err = _run([*argv, "--expert-return", "500"], capsys)
    assert rc == 0, err
    metrics = json.loads((out / "metrics.json").read_text())
    config = json.loads((out / "config.json").read_text())
    # the resolved config: Adam for the MLP score, the held-out evaluation seed
    assert config["optimizer"] == "adam" and config["lr"] == 1e-2 and config["steps"] == 30
    assert config["eval_seed"] == 1_000_000
    returns = np.load(out / "eval_returns.npy", allow_pickle=False)
    assert returns.shape == (3,)
    # a second method: the saved Q-network rolled out on the same seeds by hand
    score = MLPScore(ObservationFeatures(4), 2, hidden=(64, 64), activation=config["activation"])
    score.load_state_dict(torch.load(out / "score.pt", weights_only=True))
    env = gymnasium.make("CartPole-v1")
    by_hand = []
    for k in range(3):
        obs, _ = env.reset(seed=1_000_000 + k)
        total, done = 0.0, False
        while not done:
            with torch.no_grad():
                a = int(score(torch.as_tensor(obs, dtype=torch.float64)[None]).argmax(-1))
            obs, r, terminated, truncated, _ = env.step(a)
            total, done = total + r, terminated or truncated
        by_hand.append(total)
    np.testing.assert_array_equal(returns, by_hand)
    assert metrics["return_mean"] == pytest.approx(np.mean(by_hand))
    assert metrics["return_std"] == pytest.approx(np.std(by_hand))
    r_rand = metrics["random_return_mean"]
    assert 8 <= r_rand <= 60  # CartPole's random policy lasts about 22 steps
    assert metrics["normalized_score"] == pytest.approx(
        (np.mean(by_hand) - r_rand) / (500 - r_rand)
    )
    # train_accuracy on continuous observations: the greedy network's agreement with D_E
    d_e = Transitions.load(demos)
    with torch.no_grad():
        greedy = score(d_e.states.double()).argmax(-1)
    assert metrics["train_accuracy"] == pytest.approx(
        float((greedy == d_e.actions).double().mean())
    )
    assert "return=" in stdout


def test_same_seed_same_env_run(demos: Path, tmp_path: Path, capsys) -> None:
    results = []
    for name in ("a", "b"):
        argv = ["--demos", str(demos), *FAST, "--eval-episodes", "2", "--out", str(tmp_path / name)]
        assert _run([*argv, "--batch-size", "16"], capsys)[0] == 0
        results.append(torch.load(tmp_path / name / "score.pt", weights_only=True))
    for key in results[0]:
        assert torch.equal(results[0][key], results[1][key]), key


def test_minibatches_draw_from_both_sets_reproducibly(demos: Path) -> None:
    from lfd_torch.trainers import Batch

    problem = train.make_problem(train.parse_config(["--demos", str(demos), *FAST]))
    batch = Batch(problem.expert, problem.transitions, 2, 0.9, None)
    a = batch.sample(8, torch.Generator().manual_seed(3))
    b = batch.sample(8, torch.Generator().manual_seed(3))
    assert len(a.expert) == len(a.transitions) == 8
    assert torch.equal(a.transitions.states, b.transitions.states)
    # every drawn row is a row of its set
    rows = {tuple(x) for x in problem.transitions.states.tolist()}
    assert all(tuple(x) in rows for x in a.transitions.states.tolist())
    # a set no larger than the minibatch is used whole
    assert batch.sample(10_000, torch.Generator()).expert is problem.expert


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        ("obs-shape", r"observations have 3 values, the env's have 4"),
        ("terminated-length", r"different lengths .*terminated=5"),
        ("terminated-dtype", r"terminated must be a bool flag per transition"),
        ("batch-size-0", r"--batch-size 0: must be >= 1"),
        ("batch-size-negative", r"--batch-size -4: must be >= 1"),
        ("minari-missing", r"not found"),
    ],
)
def test_bad_env_input_exits_2_in_one_line(
    demos: Path, tmp_path: Path, capsys, change: str, pattern: str
) -> None:
    arrays = Transitions.load(demos).as_numpy()
    flags: list[str] = []
    if change == "obs-shape":
        arrays["states"], arrays["next_states"] = (
            arrays["states"][:, :3],
            arrays["next_states"][:, :3],
        )
    elif change == "terminated-length":
        arrays["terminated"] = arrays["terminated"][:5]
    elif change == "terminated-dtype":
        arrays["terminated"] = arrays["terminated"].astype(np.int64)
    elif change.startswith("batch-size"):
        flags = ["--batch-size", "0" if change.endswith("0") else "-4"]
    bad = tmp_path / "bad.npz"
    np.savez_compressed(bad, **arrays)
    source = str(bad)
    if change == "minari-missing":
        pytest.importorskip("minari")
        source = "nothing/here-v0"
    out = tmp_path / "r"
    rc, stdout, err = _run(["--demos", source, *FAST, *flags, "--out", str(out)], capsys)
    assert rc == 2
    assert re.search(pattern, err), err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and stdout == ""
    assert not out.exists() and not list(tmp_path.glob(".r.*"))


def test_observation_standardisation_is_saved_with_the_score(demos: Path) -> None:
    d = Transitions.load(demos)
    feats = ObservationFeatures.standardized(d.states)
    z = feats(d.states)
    np.testing.assert_allclose(z.mean(0).numpy(), 0.0, atol=1e-6)
    np.testing.assert_allclose(z.std(0, unbiased=False).numpy(), 1.0, atol=1e-6)
    score = MLPScore(feats, 2, generator=torch.Generator().manual_seed(0))
    fresh = MLPScore(ObservationFeatures(4), 2)
    fresh.load_state_dict(score.state_dict())
    assert torch.equal(fresh(d.states), score(d.states))


# --------------------------------------------------------------------------- CLI polish
@pytest.mark.parametrize(
    ("argv", "pattern"),
    [
        (["--gam", "0.95"], r"unknown flag --gam \(did you mean --gamma\?\)"),
        (["--algo", "rcl"], r"invalid choice: 'rcl'.*did you mean rcal\?"),
        (["--env-kwargs", '{"a": 1}'], r"--env-kwargs applies to --env IDs"),
    ],
)
def test_cli_mistakes_get_one_line(argv: list[str], pattern: str, tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    try:
        code = train.main([*argv, "--out", str(out), "--steps", "2", "--no-progress"])
    except SystemExit as exit_:  # argparse's errors exit from parse_args
        code = exit_.code
    assert code == 2
    err = capsys.readouterr().err
    assert re.search(pattern, err), err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_features_flag_is_refused_on_vector_observations(demos: Path, tmp_path: Path, capsys):
    rc, _, err = _run(["--demos", str(demos), *FAST, "--features", "rbf"], capsys)
    assert rc == 2 and "--features rbf needs a tabular env" in err


def test_help_states_each_default_once() -> None:
    text = train.build_parser().format_help()
    blocks = re.split(r"\n  (?=--)", text.split("options:", 1)[1])
    assert len(blocks) > 30
    for block in blocks:
        assert block.count("(default") <= 1, block


def test_force_replaces_a_run_and_the_directory_follows_the_umask(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    argv = ["--out", str(out), "--steps", "2", "--no-progress", "--expert-horizon", "5"]
    assert _run(argv, capsys)[0] == 0
    assert _run(argv, capsys)[0] == 2  # exists
    first = (out / "metrics.json").stat().st_mtime_ns
    assert _run([*argv, "--force"], capsys)[0] == 0
    assert (out / "metrics.json").stat().st_mtime_ns != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]  # no hidden leftovers
    import os

    umask = os.umask(0)
    os.umask(umask)
    assert (out.stat().st_mode & 0o777) == 0o777 & ~umask


@pytest.mark.integration
def test_sigterm_removes_the_hidden_run_directory(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "r"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "lfd_torch.train",
            "--out",
            str(out),
            "--steps",
            "1000000",
            "--no-progress",
        ],
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 60
    while not list(tmp_path.glob(".r.*")) and time.time() < deadline:
        time.sleep(0.1)
    assert list(tmp_path.glob(".r.*")), "the run never started"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "flags",
    [
        ["--algo", "scirl"],
        ["--algo", "mmp"],
        ["--algo", "rcal", "--score", "boosted"],
    ],
)
def test_tabular_only_learners_are_refused_on_vector_observations(
    demos: Path, tmp_path: Path, capsys, flags: list[str]
) -> None:
    out = tmp_path / "r"
    rc, stdout, err = _run(["--demos", str(demos), *FAST, *flags, "--out", str(out)], capsys)
    assert rc == 2 and "needs integer states" in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_reference_returns_are_the_recorded_experts() -> None:
    from lfd_torch.envs.reference import EXPERT_RETURNS

    recorded = json.loads((Path(__file__).parents[1] / "docs/experts/experts.json").read_text())
    tasks = recorded["tasks"]
    assert set(EXPERT_RETURNS) == set(tasks)
    for task, entry in tasks.items():
        assert EXPERT_RETURNS[task] == pytest.approx(entry["expert_return_mean"], abs=5e-3)
        # the shipped demonstrations are the recorded ones
        data = Transitions.load(Path(__file__).parents[1] / f"docs/experts/{task}.npz")
        assert data.n_trajectories == entry["episodes"] and len(data) == entry["transitions"]


def test_task_defaults_are_valid_flags_of_benchmarked_tasks() -> None:
    """Every entry of MLP_TASK_DEFAULTS names a benchmarked task and sets only fields that a
    flag sets, to a value the flag accepts (so a run resolves it exactly as the flag would)."""
    from lfd_torch.config import build_parser
    from lfd_torch.envs.reference import EXPERT_RETURNS, MLP_TASK_DEFAULTS

    for task, settings in MLP_TASK_DEFAULTS.items():
        assert task in EXPERT_RETURNS
        assert set(settings) <= {"activation", "normalize_obs"}
        argv = ["--env", task, "--score", "mlp"]
        if "activation" in settings:
            argv += ["--activation", str(settings["activation"])]
        if "normalize_obs" in settings:
            argv += ["--normalize-obs" if settings["normalize_obs"] else "--no-normalize-obs"]
        flagged = vars(build_parser().parse_args(argv))
        implied = train.parse_config(["--env", task, "--score", "mlp"])
        assert train.mlp_activation(implied) == (flagged["activation"] or "relu")
        assert train.normalizes_obs(implied) == bool(flagged["normalize_obs"])


def test_demo_episodes_keeps_the_first_trajectories(demos: Path, capsys) -> None:
    given = Transitions.load(demos)
    cfg = train.parse_config(["--demos", str(demos), *FAST, "--demo-episodes", "1"])
    expert = train.make_problem(cfg).expert
    first = given.select(given.trajectory_ids == 0)
    for name in ALL_FIELDS:
        assert torch.equal(getattr(expert, name), getattr(first, name)), name
    rc, _, err = _run(["--demos", str(demos), *FAST, "--demo-episodes", "3"], capsys)
    assert rc == 2 and "holds only 2 trajectories" in err


def test_demo_every_keeps_every_mth_transition_of_the_kept_episodes(demos: Path, capsys) -> None:
    given = Transitions.load(demos)
    flags = ["--demos", str(demos), *FAST, "--demo-episodes", "1", "--demo-every", "20"]
    expert = train.make_problem(train.parse_config(flags)).expert
    first = given.select(given.trajectory_ids == 0)
    rows = torch.arange(0, len(first.states), 20)  # one sampled episode: its rows are in order
    for name in ALL_FIELDS:
        assert torch.equal(getattr(expert, name), getattr(first, name)[rows]), name
    for bad in ("0", "-3"):
        rc, _, err = _run(["--demos", str(demos), *FAST, "--demo-every", bad], capsys)
        assert rc == 2 and f"--demo-every {bad}: must be >= 1" in err
    for flag in (["--demo-every", "20"], ["--demo-episodes", "1"]):  # nothing to select from
        rc, _, err = _run(["--algo", "classif", "--steps", "5", *flag], capsys)
        assert rc == 2 and "select from --demos FILE" in err


@pytest.mark.parametrize(
    ("flags", "pattern"),
    [
        (["--lam", "nan"], r"--lam nan: must be a finite number"),
        (["--lam", "inf"], r"--lam inf: must be a finite number"),
        (["--lr", "nan"], r"--lr nan: must be a finite number"),
        (["--gamma", "1.5"], r"--gamma 1.5: must be in \[0, 1\)"),
        (["--device", "bogus"], r"--device bogus: not a torch device"),
        (["--n-dims", "8"], r"--n-dims 8 --features tabular --algo rcal: about [\d,.]+ GiB and"),
        (["--n-dims", "12"], r"--n-dims 12: must be 1 to 9"),
        (["--n-dims", "5", "--features", "rbf"], r"over --memory-budget 8 GiB; raise"),
        (["--memory-budget", "0"], r"--memory-budget 0.0: must be a number of GiB > 0"),
        (["--algo", "scirl", "--constraint", "state-only"], r"--constraint applies to RCAL"),
        (["--algo", "classif", "--constraint", "l1:0.5"], r"not to --algo classif"),
        (["--expert-trajectories", "1e9"], r"invalid int value: '1e9'"),
        (["--expert-trajectories", "1000000000"], r"more than 10,000,000"),
        (["--hidden", "100000,100000", "--score", "mlp"], r"more than 50,000,000"),
        (["--patience", "-1"], r"--patience -1: must be >= 1"),
        (["--eval-episodes", "0"], r"--eval-episodes 0: must be >= 1"),
        (["--seed", "-1"], r"--seed -1: must be >= 0"),
        (["--eval-seed", "-5"], r"--eval-seed -5: must be >= 0"),
        (["--lr", "1e300"], r"--lr 1e\+300: too large for a step size"),
        (["--rcal-lr", "0"], r"--rcal-lr 0.0: must be > 0"),
        (["--rcal-lr", "nan"], r"--rcal-lr nan: must be a finite number"),
    ],
)
def test_bad_numbers_exit_2_before_any_work(flags, pattern, tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    try:
        code = train.main([*flags, "--out", str(out), "--no-progress"])
    except SystemExit as exit_:
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2 and re.search(pattern, err), err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and not out.exists()


def test_the_size_estimate_matches_measured_peaks_at_d4() -> None:
    """docs/benchmarks.md ("Peak memory at d = 4"): a d=4 tabular run peaks at about 0.4 GB, an
    RBF one at about 1.0 GB (its 0.4 GB basis table); the estimate is within a factor 2."""
    tab, _ = train.garnet_cost(train.TrainConfig(n_dims=4, algo="classif"))
    rbf, _ = train.garnet_cost(train.TrainConfig(n_dims=4, algo="scirl", features="rbf"))
    assert 0.2e9 < tab < 0.9e9 and 0.5e9 < rbf < 2.0e9
    big = train.TrainConfig(n_dims=5, features="rbf")
    with pytest.raises(train.UsageError, match="over --memory-budget"):
        train.check_config(big)
    train.check_config(dataclasses.replace(big, memory_budget=64.0))  # the flag raises it


def test_a_long_run_within_the_budget_states_its_estimate(capsys) -> None:
    train.check_config(train.TrainConfig(n_dims=6))  # about 3.5 GiB and 11 min: allowed
    err = capsys.readouterr().err
    assert err.startswith("note: --n-dims 6 --features tabular --algo rcal: about 3.5 GiB and 11")
    train.check_config(train.TrainConfig(n_dims=2))
    assert capsys.readouterr().err == ""


@pytest.mark.skipif(__import__("os").geteuid() == 0, reason="root writes anywhere")
def test_a_read_only_out_is_one_line(tmp_path: Path, capsys) -> None:
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    rc = train.main(["--out", str(locked / "r"), "--steps", "2", "--no-progress"])
    assert rc == 2 and "Permission denied" in capsys.readouterr().err


def test_a_full_disk_is_one_line_and_leaves_nothing(tmp_path: Path, capsys, monkeypatch) -> None:
    import errno

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "r"))

    monkeypatch.setattr(train, "_write_json", full)  # the run's first file, config.json
    rc = train.main(["--out", str(tmp_path / "r"), "--steps", "2", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "No space left on device" in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_help_and_a_bad_flag_are_answered_without_importing_torch() -> None:
    """``python -m lfd_torch.train --help`` parses with lfd_torch.config alone (fast)."""
    import subprocess
    import sys

    probe = (
        "import runpy, sys\n"
        "sys.argv = ['lfd_torch.train', '{flag}']\n"
        "try:\n"
        "    runpy.run_module('lfd_torch.train', run_name='__main__')\n"
        "except SystemExit as e:\n"
        "    print('exit', e.code, 'torch' in sys.modules)\n"
    )
    for flag, code in (("--help", 0), ("--gam", 2)):
        done = subprocess.run(
            [sys.executable, "-c", probe.format(flag=flag)], capture_output=True, text=True
        )
        assert done.stdout.strip().splitlines()[-1] == f"exit {code} False", done.stderr


@pytest.mark.parametrize(
    ("flags", "lam"),
    [
        ([], 0.01),  # --score mlp: the MLP default
        (["--lam", "0.3"], 0.3),
        (["--score", "linear"], 0.1),  # the paper's, for linear scores
    ],
)
def test_rcal_lambda_defaults_by_score_and_is_written_out(
    demos: Path, tmp_path: Path, capsys, flags: list[str], lam: float
) -> None:
    """``--lam`` left out is 0.01 for an MLP Q-network and 0.1 otherwise; ``config.json``
    holds the value used, and the trainer receives it."""
    from lfd_torch.config import parse_config
    from lfd_torch.logging import RunLogger

    out = tmp_path / "r"
    argv = ["--demos", str(demos), *FAST, "--algo", "rcal", *flags]
    assert _run([*argv, "--eval-episodes", "1", "--out", str(out)], capsys)[0] == 0
    assert json.loads((out / "config.json").read_text())["lam"] == lam
    cfg = parse_config(argv)
    trainer = train.make_trainer(cfg, train.make_problem(cfg), RunLogger(None))
    assert trainer.lam == lam
    garnet = parse_config(["--algo", "rcal"])  # a Garnet run, linear by default
    assert train.rcal_lam(garnet) == 0.1


def test_a_task_default_applies_to_mlp_runs_unless_a_flag_is_given(
    demos: Path, tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``MLP_TASK_DEFAULTS`` sets the activation and the observation scaling of an ``--score
    mlp`` run of its task; an explicit flag wins, another score or task takes ReLU on raw
    observations, and ``config.json`` records what the run used."""
    from lfd_torch.envs import reference

    tanh = {"CartPole-v1": {"activation": "tanh", "normalize_obs": True}}
    monkeypatch.setattr(reference, "MLP_TASK_DEFAULTS", tanh)
    base = ["--demos", str(demos), *FAST, "--algo", "rcal", "--eval-episodes", "1"]
    for extra, want in [
        ([], ("tanh", True)),
        (["--activation", "relu"], ("relu", True)),
        (["--no-normalize-obs"], ("tanh", False)),
        (["--score", "linear"], ("relu", False)),
    ]:
        out = tmp_path / f"r{len(list(tmp_path.iterdir()))}"
        assert _run([*base, *extra, "--out", str(out)], capsys)[0] == 0
        saved = json.loads((out / "config.json").read_text())
        assert (saved["activation"], saved["normalize_obs"]) == want, extra
        cfg = train.parse_config([*base, *extra])
        problem = train.make_problem(cfg)
        features = train.make_features(cfg, problem)
        z = features(problem.transitions.states)
        # standardised with D_R's states and successors: unit spread, unlike raw CartPole's
        # (its coordinates' std are 0.3 and below here)
        assert bool((z.std(0) - 1).abs().max() < 0.2) == want[1], extra
        if cfg.score == "mlp":
            score = train.make_score(cfg, features, 2)
            assert isinstance(score, MLPScore) and score.activation == want[0]
            act = score.net[1]
            assert isinstance(act, torch.nn.Tanh if want[0] == "tanh" else torch.nn.ReLU)
    garnet = train.parse_config(["--algo", "rcal", "--score", "mlp"])
    assert (train.mlp_activation(garnet), train.normalizes_obs(garnet)) == ("relu", False)


class ShiftedCartPole(gymnasium.Env):
    """CartPole whose actions are ``Discrete(2, start=1)``: 1 pushes left, 2 right; any other
    action is an error."""

    def __init__(self) -> None:
        self.inner = gymnasium.make("CartPole-v1").unwrapped
        self.observation_space = self.inner.observation_space
        self.action_space = gymnasium.spaces.Discrete(2, start=1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        return self.inner.reset(seed=seed, options=options)

    def step(self, action: int):
        if int(action) not in (1, 2):
            raise RuntimeError(f"action {action} is not one of this env's (1, 2)")
        return self.inner.step(int(action) - 1)


def test_an_action_space_that_starts_above_0_is_scored_with_its_own_actions(
    demos: Path, tmp_path: Path, capsys
) -> None:
    """The data hold actions shifted to [0, n); the rollouts give the env its own. The same
    demonstrations on CartPole and on CartPole with actions 1 and 2 train the same network and
    return the same episodes."""
    if "lfd-test/ShiftedCartPole-v0" not in gymnasium.registry:
        gymnasium.register(
            "lfd-test/ShiftedCartPole-v0", entry_point=ShiftedCartPole, max_episode_steps=500
        )
    flags = ["--demos", str(demos), "--score", "mlp", "--steps", "30", "--no-progress"]
    flags += ["--nonexpert-trajectories", "0", "--eval-episodes", "3"]
    flags += ["--activation", "tanh", "--no-normalize-obs"]  # CartPole-v1's task settings
    returns = []
    for i, env in enumerate(("CartPole-v1", "lfd-test/ShiftedCartPole-v0")):
        out = tmp_path / f"r{i}"
        assert train.main(["--env", env, *flags, "--out", str(out)]) == 0, capsys.readouterr()
        returns.append(np.load(out / "eval_returns.npy", allow_pickle=False))
    np.testing.assert_array_equal(returns[0], returns[1])
    assert returns[0].mean() > 20  # a trained controller, not an episode cut short


def test_garnet_nonexpert_demos_replace_the_sampled_d_ne(tmp_path: Path, capsys) -> None:
    from lfd_torch.data import sample_mdp, uniform_policy
    from lfd_torch.envs import make_garnet

    garnet = make_garnet(1, gamma=0.9, seed=0)
    d_ne = sample_mdp(
        garnet.mdp,
        uniform_policy(garnet.n_states, garnet.n_actions),
        n_trajectories=3,
        horizon=4,
        rng=np.random.default_rng(7),
    )
    path = tmp_path / "d_ne.npz"
    d_ne.save(path)
    cfg = train.parse_config(["--n-dims", "1", "--nonexpert-demos", str(path)])
    problem = train.make_problem(cfg)
    n_e = len(problem.expert)
    got = problem.transitions.select(torch.arange(n_e, len(problem.transitions)))
    for name in ("states", "actions", "next_states"):
        assert torch.equal(getattr(got, name), getattr(d_ne, name)), name
    out = tmp_path / "missing"
    argv = ["--n-dims", "1", "--nonexpert-demos", str(tmp_path / "no.npz"), "--out", str(out)]
    assert train.main(argv) == 2
    err = capsys.readouterr().err
    assert "--nonexpert-demos" in err and "no such file" in err and not out.exists()


def test_a_refused_run_removes_the_parents_it_made(demos: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "a" / "b" / "run"
    argv = ["--env", "CartPole-v1", "--demos", str(demos), "--algo", "scirl", "--out", str(out)]
    assert train.main([*argv, "--no-progress"]) == 2
    assert "needs integer states" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["--algo", "csi", "--reoptimise"],  # a Garnet: scored with its model
        ["--algo", "rcal", "--rl-steps", "100"],
    ],
)
def test_reoptimising_what_learns_no_reward_module_is_refused(
    argv: list[str], demos: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "r"
    where = [] if argv[1] == "csi" else ["--env", "CartPole-v1", "--demos", str(demos)]
    assert train.main([*where, *argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "only CSI on vector observations learns a reward" in err and not out.exists()
