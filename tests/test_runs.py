"""lfd_torch.runs: a run's greedy policy rebuilt from config.json and score.pt acts as the one the
run scored; checked by replaying the run's own evaluation episodes."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

from lfd_torch import train
from lfd_torch.runs import GreedyPolicy, load_config, load_policy, load_score
from tests.conftest import cartpole_demos


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return cartpole_demos(tmp_path_factory.mktemp("demos") / "cartpole.npz", horizon=60)


FLAGS = ["--env", "CartPole-v1", "--steps", "20", "--eval-episodes", "3", "--no-progress"]


@pytest.mark.parametrize(
    "flags",
    [
        ["--algo", "rcal", "--score", "mlp", "--normalize-obs", "--nonexpert-trajectories", "5"],
        ["--algo", "classif", "--score", "linear"],
        ["--algo", "tree"],
    ],
    ids=["rcal-mlp-standardised", "classif-linear", "tree"],
)
def test_a_reloaded_policy_replays_the_runs_evaluation(
    demos: Path, tmp_path: Path, flags: list[str]
) -> None:
    run = tmp_path / "run"
    assert train.main(["--demos", str(demos), *FLAGS, *flags, "--out", str(run)]) == 0
    cfg = load_config(run)
    env = train.make_env(cfg)
    policy = load_policy(run)
    replayed = train.rollout_returns(env, policy, cfg.eval_episodes, train.eval_seed(cfg))
    np.testing.assert_array_equal(replayed, np.load(run / "eval_returns.npy"))
    # predict: a batch at once gives what one observation at a time does, and the argmax of
    # the score function read directly
    obs = np.stack([env.reset(seed=s)[0] for s in range(8)])
    batch, state = policy.predict(obs)
    assert state is None and batch.shape == (8,)
    assert batch.tolist() == [policy(o) for o in obs]
    direct = load_score(run, env)(torch.as_tensor(obs, dtype=torch.float64)).argmax(-1)
    assert batch.tolist() == direct.tolist()
    assert policy(torch.as_tensor(obs[0])) == batch[0]  # a tensor observation too
    with pytest.raises(ValueError, match="policy.predict takes a batch"):
        policy(obs)


def test_the_action_space_start_is_added() -> None:
    from lfd_torch.features import ObservationFeatures
    from lfd_torch.scores import LinearScore

    score = LinearScore(ObservationFeatures(2), 3)
    with torch.no_grad():
        score.theta.copy_(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))  # scores x0, x1, 0
    policy = GreedyPolicy(score, action_start=-1)
    assert policy(np.array([2.0, 0.5])) == -1 and policy(np.array([0.1, 0.5])) == 0


def test_runs_it_cannot_rebuild_are_refused_with_the_reason(demos: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="is .* a run directory"):
        load_policy(tmp_path)
    garnet = tmp_path / "garnet"
    assert (
        train.main(["--algo", "classif", "--steps", "5", "--no-progress", "--out", str(garnet)])
        == 0
    )
    with pytest.raises(ValueError, match="policy.npy"):
        load_score(garnet)
    run = tmp_path / "mlp"
    assert (
        train.main(
            [
                "--demos",
                str(demos),
                *FLAGS,
                "--algo",
                "classif",
                "--score",
                "mlp",
                "--out",
                str(run),
            ]
        )
        == 0
    )
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "hidden": "7"}))
    with pytest.raises(
        ValueError,
        match="does not fit the network of config.json on an env of 4 observations and 2 actions",
    ):
        load_policy(run)
    (run / "config.json").write_text(json.dumps({**config, "hidden": 64}))
    with pytest.raises(ValueError, match="its network fields do not build one"):
        load_policy(run)
    (run / "config.json").write_text(json.dumps({**config, "bogus": 1}))
    with pytest.raises(ValueError, match="unknown fields"):
        load_policy(run)


def test_evaluate_reproduces_the_runs_metrics_and_scores_more_episodes(
    demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from lfd_torch import evaluate

    run = tmp_path / "run"
    flags = [*FLAGS, "--algo", "rcal", "--score", "mlp", "--nonexpert-trajectories", "5"]
    assert train.main(["--demos", str(demos), *flags, "--out", str(run)]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    metrics["eval_returns"] = np.load(run / "eval_returns.npy").tolist()
    out = tmp_path / "scored.json"
    assert evaluate.main([str(run), "--json", str(out)]) == 0
    again = json.loads(out.read_text())
    for key in ("return_mean", "return_std", "random_return_mean", "eval_returns"):
        assert again[key] == metrics[key], key
    assert "return=" in capsys.readouterr().out
    # more episodes from the same first seed: the run's 3 episodes come first
    more = evaluate.evaluate(str(run), episodes=5)
    assert more["eval_returns"][:3] == metrics["eval_returns"] and len(more["eval_returns"]) == 5
    assert more["eval_seed"] == again["eval_seed"] == train.eval_seed(load_config(run))
    for argv, message in (
        ([str(tmp_path / "nowhere")], "a run directory of lfd_torch.train"),
        ([str(run), "--episodes", "0"], "--episodes 0: must be >= 1"),
        ([str(run), "--env-kwargs", "[1]"], "--env-kwargs"),
        ([str(run), "--json", str(tmp_path)], "--json"),  # a directory: nothing replaces it
    ):
        assert evaluate.main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err


def test_a_config_older_than_its_flags_loads_as_the_run_it_was(demos: Path, tmp_path: Path) -> None:
    """A config.json without ``activation`` (older runs: ReLU) rebuilds a ReLU network, not the
    task's tanh default; one with ``mu`` (now ``expert_mu``) reads under the new name."""
    run = tmp_path / "relu"
    flags = [*FLAGS, "--algo", "classif", "--score", "mlp", "--activation", "relu"]
    assert train.main(["--demos", str(demos), *flags, "--out", str(run)]) == 0
    config = json.loads((run / "config.json").read_text())
    del config["activation"]
    config["mu"] = config.pop("expert_mu")
    config["mu"] = "mc"
    (run / "config.json").write_text(json.dumps(config))
    assert load_config(run).expert_mu == "monte-carlo"
    cfg = load_config(run)
    replayed = train.rollout_returns(
        train.make_env(cfg), load_policy(run), cfg.eval_episodes, train.eval_seed(cfg)
    )
    np.testing.assert_array_equal(replayed, np.load(run / "eval_returns.npy"))


def test_evaluate_lays_env_kwargs_over_the_runs_own(demos: Path, tmp_path: Path) -> None:
    from lfd_torch import evaluate

    run = tmp_path / "short"
    flags = [*FLAGS, "--algo", "classif", "--score", "linear"]
    limit = ["--env-kwargs", '{"max_episode_steps": 30}']
    assert train.main(["--demos", str(demos), *flags, *limit, "--out", str(run)]) == 0
    own = evaluate.evaluate(str(run))
    assert own["eval_returns"] == np.load(run / "eval_returns.npy").tolist()
    assert max(own["eval_returns"]) <= 30 and "normalized_score" in own
    # another kwarg keeps the run's 30-step limit, and the task's reference is no longer its
    laid = evaluate.evaluate(str(run), env_kwargs='{"sutton_barto_reward": true}')
    assert laid["env_kwargs"] == {"max_episode_steps": 30, "sutton_barto_reward": True}
    assert "normalized_score" not in laid and "expert_return_mean" not in laid
    assert laid["eval_returns"] == [0.0] * 3  # Sutton and Barto's reward: 0 until the pole falls
    longer = evaluate.evaluate(str(run), env_kwargs='{"max_episode_steps": 500}')
    assert max(longer["eval_returns"]) >= max(own["eval_returns"])


def test_evaluate_refuses_bad_input_in_one_line(
    demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from lfd_torch import evaluate

    run = tmp_path / "run"
    assert train.main(["--demos", str(demos), *FLAGS, "--algo", "classif", "--out", str(run)]) == 0
    capsys.readouterr()
    cases = [
        ([str(run), "--eval-seed", "-5"], "--eval-seed -5: must be >= 0"),
        ([str(run), "--env-kwargs", '{"max_episode_steps": "x"}'], "error:"),
    ]
    for argv, message in cases:
        assert evaluate.main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    with pytest.raises(
        ValueError, match="the env observes|this env observes 6 values, the run's observed 4"
    ):
        load_policy(run, gymnasium.make("Acrobot-v1"))
    (run / "score.pt").write_bytes(b"not a zip")
    assert evaluate.main([str(run)]) == 2
    assert "not a state dict torch.load can read" in capsys.readouterr().err
    (run / "config.json").write_text("{")
    assert evaluate.main([str(run)]) == 2
    assert "config.json: not the JSON lfd_torch.train writes" in capsys.readouterr().err
