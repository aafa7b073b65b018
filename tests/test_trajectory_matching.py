"""Trajectory-matching IRL (Proj, MWAL, MMP) on d=2 Garnets.

With the exact mu_E (oracle) and known dynamics the algorithms are in their home setting: the
feature gap must fall and the output must be far better than the random policy, and better still
with more iterations. Measured numbers (Garnet seed 0, D_E: L_E = 5, H_E = 50; T of the uniform
random policy 0.779; T of the output is the mixture's for Proj and MWAL, the reward's for MMP):

=====  =====================  ==========  ==========
algo   gap first -> last(10)  T (10 it.)  T (50 it.)
=====  =====================  ==========  ==========
Proj   1.061 -> 0.178         0.168       0.000
MWAL   1.655 -> 0.272         0.229       0.065
MMP    2.176 -> 0.550         0.052       0.019
=====  =====================  ==========  ==========
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch

from envs import make_garnet
from lfd_torch.data import Transitions, sample_mdp, uniform_policy
from lfd_torch.evaluation import (
    greedy_policy_of_reward,
    normalized_error,
    normalized_error_of_reward,
)
from lfd_torch.features import CoordinateFeatures, StateActionFeatures, TabularFeatures
from lfd_torch.logging import RunLogger
from trainers.base import Batch, FitResult
from trainers.mmp import MMPTrainer, expert_loss_table
from trainers.mwal import MWALTrainer
from trainers.proj import ProjTrainer
from trainers.trajectory_matching import (
    TrajectoryMatchingTrainer,
    expert_feature_expectations,
    make_reward_features,
)

ALGOS = {"proj": ProjTrainer, "mwal": MWALTrainer, "mmp": MMPTrainer}
# T of the output at 10 and 50 iterations, measured (module doc)
MEASURED = {"proj": (0.168, 0.000), "mwal": (0.229, 0.065), "mmp": (0.052, 0.019)}


@cache
def garnet_problem(seed: int = 0) -> tuple[object, Batch]:
    """D_E (L_E = 5, H_E = 50) and D_R = D_E ∪ D_NE (L_NE = 200, H_NE = 5): the paper's sizes."""
    g = make_garnet(2, seed=seed)
    rng = np.random.default_rng(seed)
    d_e = sample_mdp(g.mdp, g.expert_policy, n_trajectories=5, horizon=50, rng=rng)
    d_ne = sample_mdp(g.mdp, uniform_policy(100, 5), n_trajectories=200, horizon=5, rng=rng)
    return g, Batch(d_e, d_e + d_ne, 5, g.gamma, 100)


def oracle(name: str, g: object, **kwargs: object) -> TrajectoryMatchingTrainer:
    return ALGOS[name](
        features=TabularFeatures(100),
        expert_mu="oracle",
        expert_policy=g.expert_policy,  # type: ignore[attr-defined]
        **kwargs,
    )


def t_of_output(name: str, g: object, result: FitResult) -> float:
    mdp = g.mdp  # type: ignore[attr-defined]
    if name == "mmp":
        return normalized_error_of_reward(mdp, result.reward).item()
    return normalized_error(mdp, result.policy).item()


@pytest.mark.parametrize("name", list(ALGOS))
def test_known_dynamics_oracle_mu_e_learns(name: str) -> None:
    g, batch = garnet_problem()
    t_uniform = normalized_error(g.mdp, uniform_policy(100, 5)).item()
    t_out = {}
    for n in (10, 50):
        trainer = oracle(name, g, n_iterations=n)
        result = trainer.fit(batch, mdp=g.mdp)
        gaps = trainer.last_run.gaps
        assert len(gaps) == n
        assert gaps[-1] < 0.6 * gaps[0] and min(gaps) < 0.6 * gaps[0]
        assert result.metrics["feature_gap"] == gaps[-1]
        assert result.metrics["solver_calls"] == n + (name == "mmp")  # MMP: + its policy
        t_out[n] = t_of_output(name, g, result)
    assert t_out[10] == pytest.approx(MEASURED[name][0], abs=1e-3)
    assert t_out[50] == pytest.approx(MEASURED[name][1], abs=1e-3)
    assert t_out[10] < 0.35 * t_uniform
    assert t_out[50] < t_out[10]


def test_proj_mixture_is_the_projection_point() -> None:
    g, batch = garnet_problem()
    trainer = oracle("proj", g)
    result = trainer.fit(batch, mdp=g.mdp)
    gaps = trainer.last_run.gaps
    assert all(b <= a + 1e-12 for a, b in zip(gaps, gaps[1:], strict=False))  # a projection
    lam = trainer.last_run.outcome.weights
    assert bool((lam >= 0).all()) and float(lam.sum()) == pytest.approx(1.0, abs=1e-12)
    # mu_bar = sum_i lambda_i mu^(i) (mu^(0) of the uniform start included)
    mu_bar = lam @ torch.stack(trainer.mus[: len(lam)])
    gap = float((trainer.last_run.mu_expert - mu_bar).norm())
    assert gap == pytest.approx(min(gaps), abs=1e-10)
    torch.testing.assert_close(
        result.policy, torch.einsum("n,nsa->sa", lam, torch.stack(trainer.policies[: len(lam)]))
    )
    assert result.policy_suffix == "_mixture_stationary"
    # the reward is w = mu_E - mu_bar^(i-1) of the best iteration, over every (s, a)
    torch.testing.assert_close(result.reward[:, 0], trainer.last_run.outcome.theta)
    torch.testing.assert_close(result.reward, result.reward[:, :1].expand(-1, 5))


def test_mwal_weights_stay_on_the_simplex() -> None:
    g, batch = garnet_problem()
    trainer = oracle("mwal", g)
    result = trainer.fit(batch, mdp=g.mdp)
    ws = torch.stack(trainer.ws)
    assert ws.shape == (10, 100)
    assert bool((ws >= 0).all())
    torch.testing.assert_close(ws.sum(-1), torch.ones(10, dtype=torch.float64))
    theta = trainer.last_run.outcome.theta
    torch.testing.assert_close(theta, ws.mean(0))
    assert trainer.beta == pytest.approx(1 / (1 + np.sqrt(2 * np.log(100) / 10)))
    # the mixture: the uniform average of the iterates' policies
    torch.testing.assert_close(result.policy, torch.stack(trainer.last_run.policies).mean(0))
    torch.testing.assert_close(result.policy.sum(-1), torch.ones(100, dtype=torch.float64))


def test_mwal_refuses_features_outside_unit_interval() -> None:
    g, batch = garnet_problem()
    trainer = MWALTrainer(features=CoordinateFeatures(g.coords))  # coordinates run to 9
    with pytest.raises(ValueError, match=r"MWAL needs reward features in \[0, 1\]"):
        trainer.fit(batch, mdp=g.mdp)


def test_mmp_loss_and_output_policy() -> None:
    g, batch = garnet_problem()
    loss = expert_loss_table(batch.expert.states, batch.expert.actions, 100, 5)
    seen = torch.unique(batch.expert.states)
    assert float(loss.sum()) == 4 * len(seen)  # one expert action per visited state
    assert float(loss[seen, g.expert_actions[seen]].abs().sum()) == 0
    trainer = oracle("mmp", g)
    result = trainer.fit(batch, mdp=g.mdp)
    assert result.policy_suffix == "_solver"
    # its policy: the greedy policy of Q* of the returned reward (no loss augmentation)
    torch.testing.assert_close(result.policy, greedy_policy_of_reward(g.mdp, result.reward))


def test_fit_logs_the_gap_and_evaluates_the_output() -> None:
    class Recorder(RunLogger):
        def __init__(self) -> None:
            super().__init__(None)
            self.rows: list[tuple[str, float, int]] = []

        def scalar(self, tag: str, value: float, step: int) -> None:
            self.rows.append((tag, value, step))

    g, batch = garnet_problem()

    def evaluate(policy: torch.Tensor) -> dict[str, float]:
        return {"T": normalized_error(g.mdp, policy).item()}

    for name, key in (
        ("proj", "T_mixture_stationary"),
        ("mwal", "T_mixture_stationary"),
        ("mmp", "T_solver"),
    ):
        logger = Recorder()
        result = ALGOS[name](features=TabularFeatures(100), logger=logger, n_iterations=4).fit(
            batch, mdp=g.mdp, evaluate=evaluate
        )
        gaps = [(v, s) for tag, v, s in logger.rows if tag == "train/feature_gap"]
        assert [s for _, s in gaps] == [1, 2, 3, 4]
        assert gaps[-1][0] == result.metrics["feature_gap"]
        assert [r["train/feature_gap"] for r in result.history] == [v for v, _ in gaps]
        assert 0 <= result.metrics[key] < 1
        # the output policy is logged once, under its own name: eval/T is left to the reward
        assert [tag for tag, _, _ in logger.rows if tag.startswith("eval/")] == [f"eval/{key}"]
        assert result.score is None and result.reward.shape == (100, 5)


@pytest.mark.parametrize("name", list(ALGOS))
def test_deterministic(name: str) -> None:
    g, batch = garnet_problem()
    first = ALGOS[name](features=TabularFeatures(100)).fit(batch, mdp=g.mdp)
    second = ALGOS[name](features=TabularFeatures(100)).fit(batch, mdp=g.mdp)
    assert torch.equal(first.reward, second.reward) and torch.equal(first.policy, second.policy)
    assert first.reward.dtype == first.policy.dtype == torch.float64


def test_state_action_reward_features() -> None:
    g, batch = garnet_problem()
    trainer = MMPTrainer(features=TabularFeatures(100), reward_features="state-action")
    result = trainer.fit(batch, mdp=g.mdp)
    assert trainer.last_run.outcome.theta.shape == (500,)
    assert not torch.equal(result.reward, result.reward[:, :1].expand(-1, 5))  # depends on a
    assert normalized_error_of_reward(g.mdp, result.reward).item() < 0.5


def test_expert_mu_estimates() -> None:
    # two trajectories by hand: s0 a0 -> s1 a1 -> s2 a0, and s3 a1 -> s4 a1
    d = Transitions.from_numpy(
        states=np.array([0, 1, 2, 3, 4]),
        actions=np.array([0, 1, 0, 1, 1]),
        next_states=np.array([1, 2, 5, 4, 5]),
        trajectory_ids=np.array([0, 0, 0, 1, 1]),
        steps=np.array([0, 1, 2, 0, 1]),
    )
    psi = TabularFeatures(6)
    xi = make_reward_features(psi, 2)
    phi = StateActionFeatures(psi, 2)
    mc = expert_feature_expectations(d, phi, xi, 0.5, method="monte-carlo")
    by_hand = (torch.tensor([1, 0.5, 0.25, 0, 0, 0]) + torch.tensor([0, 0, 0, 1, 0.5, 0])) / 2
    torch.testing.assert_close(mc, by_hand.to(torch.float64))
    lstd = expert_feature_expectations(d, phi, xi, 0.5, method="lstd", ridge=1e-9)
    # LSTD-mu drops the last transition of each trajectory (no a'), so its chains end one step
    # early: mu(s0, a0) = xi(s0) + 0.5 mu(s1, a1) with mu(s1, a1) = xi(s1) + 0.5 mu(s2, a0) = xi(s1)
    torch.testing.assert_close(
        lstd, torch.tensor([0.5, 0.25, 0, 0.5, 0, 0], dtype=torch.float64), atol=1e-6, rtol=0
    )


def test_configuration_errors() -> None:
    g, batch = garnet_problem()
    with pytest.raises(ValueError, match="expert_policy"):
        ProjTrainer(features=TabularFeatures(100), expert_mu="oracle")
    with pytest.raises(ValueError, match="needs the model"):
        oracle("proj", g).fit(batch, mdp=None)
    with pytest.raises(ValueError, match="n_iterations"):
        ProjTrainer(features=TabularFeatures(100), n_iterations=0)
    with pytest.raises(ValueError, match="reward_features"):
        ProjTrainer(features=TabularFeatures(100), reward_features="action")  # type: ignore[arg-type]


@pytest.mark.parametrize("name", list(ALGOS))
def test_unknown_dynamics_end_to_end(name: str) -> None:
    # LSPI on D_R and LSTD-mu: two iterations keep the default run fast (the slow test runs 10)
    g, batch = garnet_problem()
    result = ALGOS[name](features=TabularFeatures(100), n_iterations=2).fit(batch, mdp=None)
    check_finite(result, 2 + (name == "mmp"))


@pytest.mark.slow
@pytest.mark.parametrize("name", list(ALGOS))
def test_unknown_dynamics_full_run(name: str) -> None:
    g, batch = garnet_problem()
    result = ALGOS[name](features=TabularFeatures(100)).fit(batch, mdp=None)
    check_finite(result, 10 + (name == "mmp"))
    assert normalized_error_of_reward(g.mdp, result.reward).item() < 0.779  # beats uniform


def check_finite(result: FitResult, calls: int) -> None:
    assert result.reward.shape == (100, 5) and bool(torch.isfinite(result.reward).all())
    assert bool(torch.isfinite(result.policy).all()) and bool((result.policy >= 0).all())
    torch.testing.assert_close(result.policy.sum(-1), torch.ones(100, dtype=torch.float64))
    assert all(np.isfinite(v) for v in result.metrics.values())
    assert result.metrics["solver_calls"] == calls
