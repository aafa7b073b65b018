"""Neural CSI on vector observations: the reward network, its file, the wrapper, re-optimisation.

Step 2 regresses ``Q(s,a) - gamma (1 - terminated) max_b Q(s',b)`` (plus the authors' samples
for the expert states' other actions) with an MLP over the observation; the network is saved as
``reward.pt`` and replaces the env's reward in :class:`~lfd_torch.rewards.LearnedReward`.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from torch import nn

from lfd_torch import train
from lfd_torch.data import Transitions
from lfd_torch.rewards import LearnedReward, RewardNetwork
from lfd_torch.trainers import Batch
from lfd_torch.trainers.csi import csi_targets
from tests.conftest import cartpole_demos


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return cartpole_demos(tmp_path_factory.mktemp("demos") / "cartpole.npz", horizon=40)


FAST = ["--env", "CartPole-v1", "--score", "mlp", "--steps", "20", "--no-progress"]


class Fixed(nn.Module):
    """Q(x) = [x_0, 2 x_0] on 2-D observations."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([x[:, 0], 2 * x[:, 0]], -1).double()


def test_csi_targets_on_observations_by_hand() -> None:
    obs = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    d = Transitions.from_numpy(
        states=obs[:2],
        actions=np.array([1, 0]),
        next_states=obs[1:],
        trajectory_ids=np.zeros(2, dtype=np.int64),
        steps=np.arange(2),
        terminated=np.array([False, True]),
    )
    states, actions, targets = csi_targets(Fixed(), Batch(d, d, 2, 0.5, None), heuristic=True)
    # r_0 = Q(s0, 1) - 0.5 max Q(s1) = 2 - 0.5 * 4 = 0; r_1 = Q(s1, 0) - 0 (terminal) = 2
    # heuristic: r_min - 1 = -1 at (s0, 0) and (s1, 1)
    assert targets.tolist() == [0.0, 2.0, -1.0, -1.0]
    assert actions.tolist() == [1, 0, 0, 1]
    assert states.tolist() == [[1.0, 0.0], [2.0, 0.0], [1.0, 0.0], [2.0, 0.0]]


def test_csi_on_cartpole_writes_a_loadable_reward_network(demos: Path, tmp_path: Path) -> None:
    out = tmp_path / "r"
    rc = train.main(
        [
            "--demos",
            str(demos),
            *FAST,
            "--algo",
            "csi",
            "--csi-head",
            "mlp",
            "--no-reoptimise",
            "--out",
            str(out),
            "--eval-episodes",
            "2",
        ]
    )
    assert rc == 0
    config = json.loads((out / "config.json").read_text())
    assert config["csi_head"] == "mlp"
    payload = torch.load(out / "reward.pt", weights_only=True)
    assert payload["obs_dim"] == 4 and payload["n_actions"] == 2 and payload["hidden"] == [64, 64]
    model = RewardNetwork.load(out / "reward.pt")
    metrics = json.loads((out / "metrics.json").read_text())
    # the head fits its own targets: rebuild them from score.pt and compare the fit's error
    from lfd_torch.features import ObservationFeatures
    from lfd_torch.scores import MLPScore

    score = MLPScore(ObservationFeatures(4), 2, activation=config["activation"])
    score.load_state_dict(torch.load(out / "score.pt", weights_only=True))
    problem = train.make_problem(
        train.parse_config(["--demos", str(demos), *FAST, "--algo", "csi"])
    )
    batch = Batch(problem.expert, problem.transitions, 2, 0.9, None)
    states, actions, targets = csi_targets(score, batch, heuristic=True)
    with torch.no_grad():
        onehot = torch.nn.functional.one_hot(actions, 2)
        rmse = float((model(states, onehot) - targets).pow(2).mean().sqrt())
    assert rmse == pytest.approx(metrics["head_rmse"], rel=1e-5, abs=1e-6)


def test_csi_by_default_rewards_transitions_with_its_q_networks_j_star(
    demos: Path, tmp_path: Path
) -> None:
    """On vector observations with an MLP Q-network, CSI's default reward is exact: ``Q(s, a) -
    gamma (1 - terminated) max_b Q(s', b)`` of step 1's network on each transition, checked by
    hand from ``score.pt`` on CartPole steps until the pole falls (a terminal step included)."""
    from lfd_torch.features import ObservationFeatures
    from lfd_torch.rewards import InverseBellmanReward, load_reward
    from lfd_torch.scores import MLPScore

    out = tmp_path / "r"
    flags = ["--algo", "csi", "--no-reoptimise", "--eval-episodes", "2", "--out", str(out)]
    assert train.main(["--demos", str(demos), *FAST, *flags]) == 0
    assert json.loads((out / "config.json").read_text())["csi_head"] == "exact"
    model = load_reward(out / "reward.pt")
    assert isinstance(model, InverseBellmanReward) and model.gamma == 0.9
    activation = json.loads((out / "config.json").read_text())["activation"]
    q = MLPScore(ObservationFeatures(4), 2, activation=activation)
    q.load_state_dict(torch.load(out / "score.pt", weights_only=True))
    env = LearnedReward(gymnasium.make("CartPole-v1"), model)
    obs, _ = env.reset(seed=5)
    terminated, steps = False, 0
    while not terminated:
        action = steps % 3 == 0  # mostly left: the pole falls within a few dozen steps
        nxt, r, terminated, truncated, info = env.step(int(action))
        with torch.no_grad():
            q_sa = float(q(torch.as_tensor(obs)[None].double())[0, int(action)])
            v = 0.0 if terminated else float(q(torch.as_tensor(nxt)[None].double()).max())
        assert r == pytest.approx(q_sa - 0.9 * v, abs=1e-12)
        assert info["true_reward"] == 1.0
        obs, steps = nxt, steps + 1
    assert 5 < steps < 200


def test_learned_reward_replaces_the_reward_and_keeps_the_dynamics() -> None:
    torch.manual_seed(0)
    model = RewardNetwork.build(4, 2, hidden=(8,))
    wrapped = LearnedReward(gymnasium.make("CartPole-v1"), model)
    plain = gymnasium.make("CartPole-v1")
    obs_w, _ = wrapped.reset(seed=3)
    obs_p, _ = plain.reset(seed=3)
    for t in range(10):
        a = t % 2
        with torch.no_grad():
            expected = float(model(torch.as_tensor(obs_w)[None].double(), torch.eye(2)[a][None])[0])
        obs_w, r, term_w, trunc_w, info = wrapped.step(a)
        obs_p, r_true, term_p, trunc_p, _ = plain.step(a)
        np.testing.assert_array_equal(obs_w, obs_p)
        assert (term_w, trunc_w) == (term_p, trunc_p)
        assert r == pytest.approx(expected, abs=1e-12) and info["true_reward"] == r_true
    with pytest.raises(ValueError, match="2 actions, the env 3"):
        LearnedReward(gymnasium.make("Acrobot-v1"), model)


def test_reoptimise_reports_the_agents_true_return(demos: Path, tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "r"
    rc = train.main(
        [
            "--demos",
            str(demos),
            *FAST,
            "--algo",
            "csi",
            "--rl-steps",
            "300",
            "--out",
            str(out),
            "--eval-episodes",
            "2",
        ]
    )
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    # a CartPole episode lasts at least 8 steps and at most 500, one reward point each
    assert 8 <= metrics["reward_return_mean"] <= 500 and metrics["reward_return_std"] >= 0
    assert metrics["rl_seconds"] > 0
    config = json.loads((out / "config.json").read_text())
    assert (config["reoptimise"], config["rl_steps"]) == (True, 300)


def test_csi_heads_other_than_mlp_are_refused_on_observations(demos: Path, tmp_path, capsys):
    rc = train.main(
        [
            "--demos",
            str(demos),
            *FAST,
            "--algo",
            "csi",
            "--csi-head",
            "ridge",
            "--no-reoptimise",
            "--out",
            str(tmp_path / "r"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "CSI's reward is exact" in err and not (tmp_path / "r").exists()


def test_reoptimise_trains_a_second_agent_on_the_changed_dynamics(
    demos: Path, tmp_path: Path, monkeypatch
) -> None:
    """With ``--transfer-env-kwargs`` the reward is re-optimised twice: on the task, then on the
    changed env (a weaker push), each agent scored on the env it was trained on. A stand-in for
    DQN records the env it is given and always pushes left, which tips the pole later when
    the push is weaker."""
    import lfd_torch.rewards as rewards

    made = []

    class Left:
        def predict(self, obs, deterministic=True):
            return np.array(0), None

    def fake(make_env, model, **kwargs):
        made.append(make_env().unwrapped.force_mag)
        return Left()

    monkeypatch.setattr(rewards, "reoptimise", fake)
    out = tmp_path / "r"
    flags = ["--algo", "csi", "--eval-episodes", "3", "--out", str(out)]
    flags += ["--transfer-env-kwargs", '{"force_mag": 2.0}']
    assert train.main(["--demos", str(demos), *FAST, *flags]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert made == [10.0, 2.0]
    # config.json: the re-optimisation the run chose, with rl-zoo3's steps for the task
    config = json.loads((out / "config.json").read_text())
    zoo = rewards.DQN_HYPERPARAMS["CartPole-v1"]["n_timesteps"]
    assert (config["reoptimise"], config["rl_steps"]) == (True, zoo)

    def left_returns(force_mag: float) -> float:
        env = gymnasium.make("CartPole-v1")
        env.unwrapped.force_mag = force_mag
        returns = train.rollout_returns(env, lambda obs: 0, 3, 1_000_000)
        return float(returns.mean())

    assert m["reward_return_mean"] == left_returns(10.0)
    assert m["transfer_reward_return_mean"] == left_returns(2.0)
    assert m["transfer_reward_return_mean"] > m["reward_return_mean"]


def test_the_transition_reward_of_a_q_network_has_it_as_optimal_q_on_any_dynamics() -> None:
    """``r(s, a, s') = Q(s, a) - gamma max_b Q(s', b)`` (InverseBellmanReward) on one-hot
    observations of a random MDP: its expected reward under a kernel P is ``J*_P Q``, and the
    exact solver's optimal Q-function of that reward is Q, for the kernel the Q-network was
    fitted on and for any other (docs/transfer.md): such a reward carries the policy only."""
    from lfd_torch.features import ObservationFeatures
    from lfd_torch.mdp import TabularMDP, solve
    from lfd_torch.rewards import InverseBellmanReward
    from lfd_torch.scores import MLPScore

    torch.manual_seed(0)
    n_s, n_a, gamma = 7, 3, 0.8
    # in float64: float32 rows computed one at a time and seven at a time round differently
    # (by 3e-8 on some CPUs), which is not what this checks
    net = MLPScore(ObservationFeatures(n_s), n_a, hidden=(16,)).double()
    model = InverseBellmanReward(net, gamma)
    eye = torch.eye(n_s, dtype=torch.float64)
    with torch.no_grad():
        q = net(eye).to(torch.float64)  # [S, A]
    rng = np.random.default_rng(3)
    for _ in range(3):  # three random kernels
        ns = rng.integers(0, n_s, size=(n_s, n_a, 2))
        probs = rng.dirichlet(np.ones(2), size=(n_s, n_a))
        reward = torch.zeros(n_s, n_a, dtype=torch.float64)
        with torch.no_grad():
            for s in range(n_s):
                for a in range(n_a):
                    for k in range(2):
                        r = model.transition(
                            eye[s : s + 1],
                            torch.tensor([a]),
                            eye[ns[s, a, k]][None],
                            torch.tensor([False]),
                        )
                        reward[s, a] += float(probs[s, a, k]) * float(r[0])
        mdp = TabularMDP(ns, probs, reward.numpy(), gamma)
        torch.testing.assert_close(solve(mdp).q, q, rtol=0, atol=1e-9)
    # terminal transitions: no successor value
    with torch.no_grad():
        r = model.transition(eye[:1], torch.tensor([1]), eye[1:2], torch.tensor([True]))
    assert float(r[0]) == pytest.approx(float(q[0, 1]), abs=1e-12)


def test_the_activation_flag_reaches_the_q_network_the_head_and_reward_pt(
    demos: Path, tmp_path: Path
) -> None:
    """``--activation tanh`` builds step 1's Q-network and the regression head with tanh; the
    head's ``reward.pt`` says so and rebuilds it; the fit's error recomputed from the files
    matches only with the activation the run used."""
    from lfd_torch.features import ObservationFeatures
    from lfd_torch.rewards import load_reward
    from lfd_torch.scores import MLPScore

    out = tmp_path / "r"
    flags = [*FAST, "--algo", "csi", "--csi-head", "mlp", "--activation", "tanh"]
    argv = ["--demos", str(demos), *flags, "--no-reoptimise", "--eval-episodes", "1"]
    assert train.main([*argv, "--out", str(out)]) == 0
    assert json.loads((out / "config.json").read_text())["activation"] == "tanh"
    assert torch.load(out / "reward.pt", weights_only=True)["activation"] == "tanh"
    model = load_reward(out / "reward.pt")
    assert isinstance(model, RewardNetwork)
    kinds = {type(m) for m in model.net.net}
    assert nn.Tanh in kinds and nn.ReLU not in kinds
    problem = train.make_problem(train.parse_config(["--demos", str(demos), *flags]))
    batch = Batch(problem.expert, problem.transitions, 2, 0.9, None)
    state = torch.load(out / "score.pt", weights_only=True)
    metrics = json.loads((out / "metrics.json").read_text())
    errors = {}
    for activation in ("tanh", "relu"):
        score = MLPScore(ObservationFeatures(4), 2, activation=activation)
        score.load_state_dict(state)
        states, actions, targets = csi_targets(score, batch, heuristic=True)
        with torch.no_grad():
            onehot = torch.nn.functional.one_hot(actions, 2)
            errors[activation] = float((model(states, onehot) - targets).pow(2).mean().sqrt())
    assert errors["tanh"] == pytest.approx(metrics["head_rmse"], rel=1e-5, abs=1e-6)
    assert errors["relu"] != pytest.approx(metrics["head_rmse"], rel=1e-3)


def test_a_reward_file_without_an_activation_reads_as_relu(tmp_path: Path) -> None:
    """``reward.pt`` files written before the activation was recorded hold ReLU networks."""
    from lfd_torch.rewards import load_reward

    torch.manual_seed(0)
    model = RewardNetwork.build(3, 2, hidden=(8,))
    path = tmp_path / "reward.pt"
    model.save(path)
    payload = torch.load(path, weights_only=True)
    del payload["activation"]
    torch.save(payload, path)
    again = load_reward(path)
    assert isinstance(again, RewardNetwork) and nn.ReLU in {type(m) for m in again.net.net}
    obs = torch.randn(5, 3)
    onehot = torch.nn.functional.one_hot(torch.tensor([0, 1, 1, 0, 1]), 2)
    with torch.no_grad():
        torch.testing.assert_close(again(obs, onehot), model(obs, onehot), rtol=0, atol=0)


def test_reward_pt_keeps_the_parameters_dtype(tmp_path: Path) -> None:
    """A float64 network reloads as float64, every output the same bit for bit; a file without
    the field reads as float32 (the CLI's networks)."""
    from lfd_torch.features import ObservationFeatures
    from lfd_torch.rewards import InverseBellmanReward, StateValueReward, load_reward
    from lfd_torch.scores import MLPScore

    torch.manual_seed(0)
    net = MLPScore(ObservationFeatures(4), 2, hidden=(8,)).double()
    obs = torch.randn(5, 4, dtype=torch.float64)
    for model in (InverseBellmanReward(net, 0.9), StateValueReward(net)):
        model.save(tmp_path / "r.pt")
        back = load_reward(tmp_path / "r.pt")
        assert next(back.net.parameters()).dtype == torch.float64
        assert torch.equal(back.net(obs), net(obs))
    payload = torch.load(tmp_path / "r.pt", weights_only=True)
    del payload["dtype"]
    payload["state_dict"] = {k: v.float() for k, v in payload["state_dict"].items()}
    torch.save(payload, tmp_path / "old.pt")
    assert next(load_reward(tmp_path / "old.pt").net.parameters()).dtype == torch.float32
    payload["dtype"] = "object"
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="parameter dtype 'object'"):
        load_reward(tmp_path / "bad.pt")
