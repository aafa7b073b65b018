"""CSI's ``value`` head: the state reward ``R(s) = max_a Q(s, a)`` (docs/reward_priors.md).

On tables it is :func:`~lfd_torch.trainers.csi.value_reward` of step 1's score; on vector
observations a :class:`~lfd_torch.rewards.StateValueReward` over step 1's Q-network, saved as
``reward.pt``. The CLI's T and T' of a value-head run are recomputed by a dense numpy solve.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

from lfd_torch import train
from lfd_torch.data import sample_env, sample_mdp, uniform_policy
from lfd_torch.envs import make_garnet
from lfd_torch.features import ObservationFeatures, TabularFeatures
from lfd_torch.rewards import LearnedReward, StateValueReward, load_reward
from lfd_torch.scores import LinearScore, MLPScore
from lfd_torch.trainers import Batch, ClassifTrainer, CSITrainer
from lfd_torch.trainers.csi import value_reward
from tests.dense_solver import reward_t as dense_t


def test_value_reward_by_hand() -> None:
    q = torch.tensor([[1.0, 3.0, -2.0], [2.0, 0.0, 2.0]], dtype=torch.float64)
    expected = torch.tensor([[3.0, 3.0, 3.0], [2.0, 2.0, 2.0]], dtype=torch.float64)
    torch.testing.assert_close(value_reward(q), expected, rtol=0, atol=0)


@pytest.mark.parametrize("with_model", [True, False])
def test_the_value_head_is_step_1s_value_with_or_without_the_model(with_model: bool) -> None:
    """``reward[s, a] = max_b Q(s, b)`` of step 1's score for every action, and the head never
    reads the model (``mdp=None`` works)."""
    garnet = make_garnet(1, seed=4)
    rng = np.random.default_rng(0)
    expert = sample_mdp(garnet.mdp, garnet.expert_policy, n_trajectories=3, horizon=8, rng=rng)
    rand = uniform_policy(garnet.n_states, garnet.n_actions)
    nonexpert = sample_mdp(garnet.mdp, rand, n_trajectories=20, horizon=3, rng=rng)
    batch = Batch(expert, expert + nonexpert, garnet.n_actions, 0.9, garnet.n_states)
    features = TabularFeatures(garnet.n_states)
    step1 = ClassifTrainer(score=LinearScore(features, garnet.n_actions), steps=30).fit(batch)
    result = CSITrainer(score_trainer=ClassifTrainer(), head="value", step1=step1).fit(
        batch, mdp=garnet.mdp if with_model else None
    )
    with torch.no_grad():
        q = step1.score(torch.arange(garnet.n_states)).to(torch.float64)
    torch.testing.assert_close(result.reward, q.max(-1, keepdim=True).values.expand_as(q))
    assert bool((result.reward == result.reward[:, :1]).all())  # state-only


@pytest.mark.parametrize("model", [[], ["--no-known-dynamics"]])
def test_cli_value_head_is_the_scores_max_and_scores_equal_a_dense_recomputation(
    tmp_path: Path, model
) -> None:
    """``reward.npy`` is ``max_a`` of the saved score (``score.pt``, a tabular linear score),
    and the CLI's T and T' of it equal a dense numpy solve, on a d=2 Garnet where neither is 0."""
    out = tmp_path / "r"
    argv = ["--algo", "csi", "--csi-head", "value", "--constraint", "state-only", *model]
    argv += ["--n-dims", "2", "--garnet-seed", "9601", "--transfer-seed", "19601", "--score"]
    argv += ["linear", "--steps", "60", "--no-progress", "--out", str(out)]
    assert train.main(argv) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert json.loads((out / "config.json").read_text())["csi_head"] == "value"
    reward = np.load(out / "reward.npy", allow_pickle=False)
    n_states, n_actions = reward.shape
    score = LinearScore(TabularFeatures(n_states), n_actions)
    score.load_state_dict(torch.load(out / "score.pt", weights_only=True))
    with torch.no_grad():
        q = score(torch.arange(n_states)).to(torch.float64).numpy()
    np.testing.assert_allclose(reward, np.repeat(q.max(1, keepdims=True), n_actions, 1), atol=1e-12)
    assert not np.allclose(reward, np.repeat(q.mean(1, keepdims=True), n_actions, 1))
    t, t2 = dense_t(out / "mdp.npz", reward), dense_t(out / "mdp_transfer.npz", reward)
    assert min(t, t2) > 0.01  # a Garnet where the scores say something
    assert metrics["T"] == pytest.approx(t, abs=1e-9)
    assert metrics["T_transfer"] == pytest.approx(t2, abs=1e-9)


def test_state_value_reward_reads_the_networks_max_and_round_trips(tmp_path: Path) -> None:
    net = MLPScore(
        ObservationFeatures(4), 2, hidden=(8,), generator=torch.Generator().manual_seed(0)
    )
    model = StateValueReward(net)
    obs = torch.randn(5, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        v = net(obs).to(torch.float64).max(-1).values
        torch.testing.assert_close(model.table(obs), v[:, None].expand(-1, 2))
        onehot = torch.eye(2, dtype=torch.float64)[[0, 1, 1, 0, 1]]
        torch.testing.assert_close(model(obs, onehot), v)
    model.save(tmp_path / "reward.pt")
    again = load_reward(tmp_path / "reward.pt")
    assert isinstance(again, StateValueReward)
    with torch.no_grad():
        torch.testing.assert_close(again.table(obs), model.table(obs), rtol=0, atol=0)
    env = LearnedReward(gymnasium.make("CartPole-v1"), again)
    x, _ = env.reset(seed=2)
    for t in range(5):
        with torch.no_grad():
            expected = float(net(torch.as_tensor(x, dtype=torch.float64)[None]).max())
        x, r, terminated, _, info = env.step(t % 2)
        assert r == pytest.approx(expected, abs=1e-12) and info["true_reward"] == 1.0
        if terminated:
            break


def _controller(obs: np.ndarray, rng: np.random.Generator | None = None) -> int:
    return int(3 * obs[2] + obs[3] + 0.1 * obs[0] + 0.3 * obs[1] > 0)


def test_cli_value_head_on_cartpole_writes_a_state_value_reward(tmp_path: Path) -> None:
    demos = tmp_path / "cartpole.npz"
    env = gymnasium.make("CartPole-v1")
    sample_env(env, _controller, n_trajectories=2, horizon=30, rng=0).save(demos)
    out = tmp_path / "r"
    flags = ["--env", "CartPole-v1", "--demos", str(demos), "--score", "mlp", "--steps", "20"]
    flags += ["--algo", "csi", "--csi-head", "value", "--no-reoptimise", "--eval-episodes", "2"]
    assert train.main([*flags, "--no-progress", "--out", str(out)]) == 0
    model = load_reward(out / "reward.pt")
    assert isinstance(model, StateValueReward)
    activation = json.loads((out / "config.json").read_text())["activation"]
    q = MLPScore(ObservationFeatures(4), 2, activation=activation)
    q.load_state_dict(torch.load(out / "score.pt", weights_only=True))
    obs = torch.randn(6, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        torch.testing.assert_close(model.table(obs)[:, 0], q(obs).to(torch.float64).max(-1).values)


def test_cli_value_head_on_observations_needs_a_q_network(tmp_path: Path, capsys) -> None:
    demos = tmp_path / "cartpole.npz"
    env = gymnasium.make("CartPole-v1")
    sample_env(env, _controller, n_trajectories=1, horizon=10, rng=0).save(demos)
    out = tmp_path / "r"
    argv = ["--env", "CartPole-v1", "--demos", str(demos), "--score", "linear", "--algo", "csi"]
    argv += ["--csi-head", "value", "--no-reoptimise", "--no-progress", "--out", str(out)]
    assert train.main(argv) == 2
    err = capsys.readouterr().err
    assert "--csi-head value on vector observations reads a Q-network" in err
    assert not out.exists()


def test_value_lines_in_sweeps_are_csi_with_the_value_head_and_irl_in_transfer() -> None:
    from lfd_torch.experiments.figures import FIGURES, algorithm_overrides
    from lfd_torch.experiments.transfer import is_irl

    for fig in (FIGURES[7], FIGURES[8]):  # with and without the model: the same head
        line = algorithm_overrides("CSI-linear-value+state-only", fig)
        assert (line["algo"], line["score"], line["csi_head"]) == ("csi", "linear", "value")
        assert line["constraint"] == ["state-only"]
        assert algorithm_overrides("CSI-value", fig)["score"] == "boosted"
    assert is_irl("CSI-linear-value+state-only") and is_irl("CSI-value")


def test_a_value_line_in_a_transfer_unit_equals_its_own_run() -> None:
    """CSI-linear-value+state-only in a transfer unit (its RCAL step fitted as a hidden line
    first) gives the T and T_transfer of ``fit_problem`` on the same config and data."""
    import dataclasses

    from lfd_torch.experiments.figures import Sweep
    from lfd_torch.experiments.runner import Unit, run_unit, transfer_seed, unit_config, unit_data
    from lfd_torch.train import Evaluator, fit_problem, garnet_problem

    name = "CSI-linear-value+state-only"
    sweep = Sweep(
        figures=(7,), algorithms=(name,), h_grid=(10,), n_garnets=1, n_datasets=1, steps=30
    )
    sweep = dataclasses.replace(sweep, transfer=True)
    unit = Unit(7, 0, 0)
    (record,) = run_unit(sweep, unit, "x")
    cfg = unit_config(sweep, unit, name, 10)
    garnet = make_garnet(2, gamma=sweep.gamma, seed=0)
    problem = garnet_problem(garnet, *unit_data(sweep, unit, garnet, 10), sweep.gamma)
    result, m = fit_problem(cfg, problem, evaluator=Evaluator(garnet.mdp))
    assert bool((result.reward == result.reward[:, :1]).all())
    assert record["T"] == pytest.approx(m["T"], abs=1e-9)
    target = Evaluator(garnet.transferred(seed=transfer_seed(0)).mdp)
    assert record["T_transfer"] == pytest.approx(target.output(result), abs=1e-9)
