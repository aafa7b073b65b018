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

These numbers are documentation, not assertions: the tests check the runs against truths computed
apart from the trainers, by dense linear algebra on the model (:func:`occupancy`,
:func:`q_of_policy`). The key one, for state-only tabular features and R_E = w_E^T psi (w_E the
indicator of the reward states): mu^pi(rho) is the rho-discounted state occupancy of pi, so
E_rho V^pi = w_E . mu^pi and, the expert being optimal (V_E >= V^pi everywhere),
T(pi) = w_E . (mu_E - mu^pi) / E_rho V_E. For a mixture, linearity gives
sum_i lambda_i T(pi_i) = w_E . (mu_E - mu_bar) / E_rho V_E <= ||w_E|| ||mu_E - mu_bar|| / E_rho V_E.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch
from torch import Tensor

from lfd_torch.data import Transitions, sample_mdp, uniform_policy
from lfd_torch.envs import make_garnet
from lfd_torch.evaluation import (
    expert_value,
    greedy_policy_of_reward,
    normalized_error,
    normalized_error_of_reward,
)
from lfd_torch.features import CoordinateFeatures, StateActionFeatures, TabularFeatures
from lfd_torch.logging import RunLogger
from lfd_torch.mdp import TabularMDP
from lfd_torch.trainers.base import Batch, FitResult
from lfd_torch.trainers.mmp import MMPTrainer, expert_loss_table
from lfd_torch.trainers.mwal import MWALTrainer
from lfd_torch.trainers.proj import ProjTrainer
from lfd_torch.trainers.trajectory_matching import (
    MatchingProblem,
    TrajectoryMatchingTrainer,
    expert_feature_expectations,
    make_reward_features,
)
from tests.test_solvers import N_PER_PAIR, exact_count_data

ALGOS = {"proj": ProjTrainer, "mwal": MWALTrainer, "mmp": MMPTrainer}


def dense_kernel(mdp: TabularMDP) -> Tensor:
    """``P[s, a, s']`` summed by hand from the successor table (numpy, not the library's)."""
    s, a, b = mdp.next_states.shape
    p = np.zeros((s, a, s))
    ii, jj, _ = np.indices((s, a, b))
    np.add.at(p, (ii, jj, mdp.next_states.numpy()), mdp.probs.numpy())
    return torch.as_tensor(p)


def occupancy(mdp: TabularMDP, policy: Tensor, gamma: float | None = None) -> Tensor:
    """``(1/S) 1^T (I - gamma P_pi)^{-1}``, ``[S]``: the rho-discounted occupancy of ``policy``,
    i.e. ``mu^pi(rho)`` for the tabular state features ``xi(s, a) = e_s``."""
    g = float(mdp.gamma) if gamma is None else gamma
    p_pi = torch.einsum("sa,sat->st", policy.to(torch.float64), dense_kernel(mdp))
    n = mdp.n_states
    return torch.linalg.inv(torch.eye(n, dtype=torch.float64) - g * p_pi).mean(0)


def q_of_policy(mdp: TabularMDP, policy: Tensor, reward: Tensor) -> Tensor:
    """``Q^pi = r + gamma P V^pi`` with ``V^pi = (I - gamma P_pi)^{-1} r_pi``, ``[S, A]``."""
    p, g, pi = dense_kernel(mdp), float(mdp.gamma), policy.to(torch.float64)
    p_pi = torch.einsum("sa,sat->st", pi, p)
    r_pi = (pi * reward).sum(-1)
    v = torch.linalg.solve(torch.eye(mdp.n_states, dtype=torch.float64) - g * p_pi, r_pi)
    return reward + g * torch.einsum("sat,t->sa", p, v)


def assert_best_response(mdp: TabularMDP, policy: Tensor, reward: Tensor) -> None:
    """``policy`` is optimal for ``reward`` and uniform over the greedy set of Q* (SPEC 5).

    Policy improvement theorem: pi is optimal iff it plays only greedy actions of its own Q^pi,
    and then Q^pi = Q*, so the greedy set is read off Q^pi (no call to the library's solver)."""
    q = q_of_policy(mdp, policy, reward)
    tol = 1e-9 * (1 + float(q.abs().max()))
    greedy = q >= q.amax(-1, keepdim=True) - tol
    assert bool(((policy > 0) <= greedy).all()), "a non-greedy action of its own Q^pi"
    uniform = greedy.to(torch.float64) / greedy.sum(-1, keepdim=True)
    torch.testing.assert_close(policy, uniform, atol=1e-12, rtol=0)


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
    mdp = g.mdp
    w_e = mdp.reward[:, 0]  # R_E = w_E^T psi: state-only, 1 on the reward states
    assert torch.equal(mdp.reward, w_e[:, None].expand(-1, 5)) and float(w_e.sum()) == 10
    # E_rho V_E and mu_E by dense solves; the expert is optimal: E_rho V_E = E_rho V*
    mu_e = occupancy(mdp, g.expert_policy)
    v_e_mean = float(w_e @ mu_e)
    assert v_e_mean == pytest.approx(float(expert_value(mdp).mean()), rel=1e-12)
    # T of the uniform policy from its own dense evaluation: E_rho (V_E - V_U) / E_rho V_E
    t_uniform = float(w_e @ (mu_e - occupancy(mdp, uniform_policy(100, 5)))) / v_e_mean
    assert normalized_error(mdp, uniform_policy(100, 5)).item() == pytest.approx(
        t_uniform, abs=1e-12
    )
    t_out = {}
    for n in (10, 50):
        trainer = oracle(name, g, n_iterations=n)
        result = trainer.fit(batch, mdp=mdp)
        run = trainer.last_run
        gaps = run.gaps
        assert len(gaps) == n
        assert gaps[-1] < 0.6 * gaps[0] and min(gaps) < 0.6 * gaps[0]
        assert result.metrics["feature_gap"] == gaps[-1]
        assert result.metrics["solver_calls"] == n + (name == "mmp")  # MMP: + its policy
        torch.testing.assert_close(run.mu_expert, mu_e, atol=1e-12, rtol=0)
        # every iterate: the library's T (policy evaluation, |.| / mean |V_E|) against
        # w_E . (mu_E - mu^pi) / E_rho V_E from the trainer's mu^pi
        t_iterates = normalized_error(mdp, torch.stack(run.policies))
        by_mu = (w_e @ (mu_e[:, None] - torch.stack(run.mus).T)) / v_e_mean
        torch.testing.assert_close(t_iterates, by_mu, atol=1e-12, rtol=0)
        if name != "mmp":
            # the mixture's T (one iterate per episode, lfd_torch.train's T_mixture) and its
            # Cauchy-Schwarz bound by the gap of the mixture's mu (Proj: its best iteration's)
            out = run.outcome
            lam, policies = out.weights, out.policies
            mus = torch.stack(trainer.mus[: len(lam)] if name == "proj" else run.mus)
            t_mixture = float(lam @ normalized_error(mdp, policies))
            mu_bar = lam @ mus
            assert t_mixture == pytest.approx(float(w_e @ (mu_e - mu_bar)) / v_e_mean, abs=1e-12)
            gap = min(gaps) if name == "proj" else gaps[-1]
            assert float((mu_e - mu_bar).norm()) == pytest.approx(gap, abs=1e-12)
            assert t_mixture <= float(w_e.norm()) * gap / v_e_mean + 1e-12
        else:
            # MMP's output: the greedy policy of its reward, mu^pi by a dense solve
            t_reward = normalized_error_of_reward(mdp, result.reward).item()
            mu_out = occupancy(mdp, result.policy)
            assert t_reward == pytest.approx(float(w_e @ (mu_e - mu_out)) / v_e_mean, abs=1e-12)
        t_out[n] = t_of_output(name, g, result)
    # learning: far better than the random policy, and better with more iterations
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


def test_mwal_follows_syed_schapire_algorithm_1() -> None:
    g, batch = garnet_problem()
    mdp, gamma, k, n = g.mdp, g.gamma, 100, 10
    trainer = oracle("mwal", g)
    result = trainer.fit(batch, mdp=mdp)
    run = trainer.last_run
    ws, mus, mu_e = torch.stack(trainer.ws), torch.stack(run.mus), run.mu_expert
    assert ws.shape == (n, k) and len(run.policies) == n
    # Algorithm 1: beta = 1 / (1 + sqrt(2 ln k / T)), W^(1) = 1, w^(t) = W^(t) / sum W^(t),
    # G^(t) = ((1 - gamma)(mu^(t) - mu_E) + 2) / 4 in [0, 1], W^(t+1) = W^(t) beta^G^(t)
    beta = 1 / (1 + np.sqrt(2 * np.log(k) / n))
    assert trainer.beta == pytest.approx(beta, rel=1e-15)
    big_w = torch.ones(k, dtype=torch.float64)
    for t in range(n):
        torch.testing.assert_close(ws[t], big_w / big_w.sum(), atol=1e-15, rtol=1e-12)
        # pi^(t): optimal for R = w^(t) . xi, uniform over its greedy set (dense check), and
        # the exact policy iteration's answer from a cold start
        reward = ws[t][:, None].expand(-1, 5)
        assert_best_response(mdp, run.policies[t], reward)
        assert torch.equal(run.policies[t], greedy_policy_of_reward(mdp, reward))
        # mu^(t): the exact feature expectations of pi^(t) (dense occupancy)
        torch.testing.assert_close(mus[t], occupancy(mdp, run.policies[t]), atol=1e-12, rtol=0)
        g_t = ((1 - gamma) * (mus[t] - mu_e) + 2) / 4
        assert bool((g_t >= 0).all() and (g_t <= 1).all())
        big_w = big_w * beta**g_t
    # the output: the average w^(t) as the reward, the uniform mixture of pi^(1..T)
    torch.testing.assert_close(run.outcome.theta, ws.mean(0))
    torch.testing.assert_close(result.reward, ws.mean(0)[:, None].expand(-1, 5))
    torch.testing.assert_close(result.policy, torch.stack(run.policies).mean(0))
    # the logged gap is that of the mixture's mu, the mean of the mu^(t)
    torch.testing.assert_close(
        torch.tensor(run.gaps, dtype=torch.float64),
        (mu_e - mus.cumsum(0) / torch.arange(1, n + 1)[:, None]).norm(dim=-1),
        atol=1e-12,
        rtol=0,
    )


def _mwal_at(mu_e: Tensor, gamma: float = 0.9) -> tuple[MWALTrainer, MatchingProblem]:
    """MWAL started on a stand-in problem with k = 4 reward features in [0, 1]."""
    gen = torch.Generator().manual_seed(0)
    xi = torch.rand(6, 2, 4, generator=gen, dtype=torch.float64)
    none = torch.zeros(0, dtype=torch.long)
    empty = Transitions(none, none, none, none, none)
    problem = MatchingProblem(None, xi, mu_e, Batch(empty, empty, 2, gamma, 6))  # type: ignore[arg-type]
    trainer = MWALTrainer(features=TabularFeatures(6), n_iterations=4)
    trainer.start(problem)
    return trainer, problem


def test_mwal_keeps_finite_weights_when_an_estimate_blows_up() -> None:
    """A sampled mu far outside [0, 1/(1 - gamma)] (LSTD-mu off policy): beta^G over- and
    underflows, the weights go on in log space, the same update, and stay a distribution."""
    mu_e = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    trainer, problem = _mwal_at(mu_e)
    trainer.candidate(1, problem)
    ok = torch.tensor([1.5, 2.0, 2.5, 4.0], dtype=torch.float64)
    trainer.update(1, torch.empty(0), ok, problem)
    g = ((1 - 0.9) * (ok - mu_e) + 2) / 4
    assert trainer.log_w is None  # in range: the product form, as Syed & Schapire write it
    assert torch.equal(trainer.big_w, torch.ones(4, dtype=torch.float64) * trainer.beta**g)
    w_before = trainer.big_w.clone()
    trainer.candidate(2, problem)
    wild = torch.tensor([-2.5e5, 2.0, 1e5, 4.0], dtype=torch.float64)  # G ~ -6250 .. 2500
    trainer.update(2, torch.empty(0), wild, problem)
    g2 = ((1 - 0.9) * (wild - mu_e) + 2) / 4
    assert not torch.isfinite(w_before * trainer.beta**g2).all()  # the product overflows
    assert trainer.log_w is not None
    torch.testing.assert_close(trainer.log_w, torch.log(w_before) + g2 * np.log(trainer.beta))
    reward = trainer.candidate(3, problem)
    w3 = trainer.ws[-1]
    assert torch.isfinite(w3).all() and torch.isfinite(reward).all()
    assert float(w3.sum()) == pytest.approx(1.0)
    # the feature the learner fell furthest short of the expert on takes all the weight
    assert torch.equal(w3, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64))
    with pytest.raises(FloatingPointError, match="LSTD-mu diverged"):
        trainer.update(3, torch.empty(0), torch.full((4,), float("nan")), problem)


def test_mwal_refuses_features_outside_unit_interval() -> None:
    g, batch = garnet_problem()
    trainer = MWALTrainer(features=CoordinateFeatures(g.coords))  # coordinates run to 9
    with pytest.raises(ValueError, match=r"MWAL needs reward features in \[0, 1\]"):
        trainer.fit(batch, mdp=g.mdp)


def test_mmp_loss_and_subgradient_steps() -> None:
    g, batch = garnet_problem()
    mdp = g.mdp
    loss = expert_loss_table(batch.expert.states, batch.expert.actions, 100, 5)
    seen = torch.unique(batch.expert.states)
    assert float(loss.sum()) == 4 * len(seen)  # one expert action per visited state
    assert float(loss[seen, g.expert_actions[seen]].abs().sum()) == 0
    # the loss by hand: l(s, a) = 1 at the expert's states, for every action but the expert's
    by_hand = torch.zeros(100, 5, dtype=torch.float64)
    by_hand[seen] = 1.0
    by_hand[seen, g.expert_actions[seen]] = 0.0
    lam, step, n = 0.05, 1.5, 10
    trainer = oracle("mmp", g, lam=lam, step=step)
    result = trainer.fit(batch, mdp=mdp)
    assert result.policy_suffix == "_solver"
    run = trainer.last_run
    mu_e = run.mu_expert
    # Ratliff et al.'s subgradient method, rebuilt: theta_0 = 0; pi~_t optimal for the
    # loss-augmented R = theta_{t-1} . xi + l; g_t = mu^{pi~_t} - mu_E + lam theta_{t-1};
    # theta_t = theta_{t-1} - step / sqrt(t) g_t
    theta = torch.zeros(100, dtype=torch.float64)
    for t in range(1, n + 1):
        policy, mu = run.policies[t - 1], run.mus[t - 1]
        augmented = theta[:, None].expand(-1, 5) + by_hand
        assert_best_response(mdp, policy, augmented)
        assert torch.equal(policy, greedy_policy_of_reward(mdp, augmented))
        torch.testing.assert_close(mu, occupancy(mdp, policy), atol=1e-12, rtol=0)
        torch.testing.assert_close(
            torch.tensor(run.gaps[t - 1], dtype=torch.float64), (mu_e - mu).norm()
        )
        theta = theta - step / np.sqrt(t) * (mu - mu_e + lam * theta)
    torch.testing.assert_close(run.outcome.theta, theta, atol=1e-12, rtol=0)
    torch.testing.assert_close(result.reward, theta[:, None].expand(-1, 5), atol=1e-12, rtol=0)
    # its policy: optimal for the returned reward (no loss augmentation), by a dense check
    assert_best_response(mdp, result.policy, result.reward)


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


@pytest.mark.parametrize("name", list(ALGOS))
def test_unknown_dynamics_mus_are_exact_in_the_ridge_model(name: str) -> None:
    """On data where every (s, a) appears N_PER_PAIR times with successors in the proportions
    of a (rounded) Garnet (tests/test_solvers.py), off-policy LSTD-mu with ridge r is exact in
    the equivalent model: features c xi, discount c gamma, c = n / (n + r). So every mu^pi(rho)
    the trainer records is c times the dense occupancy of pi under the discount c gamma."""
    mdp, data = exact_count_data()
    g, garnet_batch = garnet_problem()
    batch = Batch(garnet_batch.expert, data, 5, g.gamma, 100)  # D_R: the counted data only
    mu_ridge = 0.1
    trainer = ALGOS[name](features=TabularFeatures(100), n_iterations=3, mu_ridge=mu_ridge)
    result = trainer.fit(batch, mdp=None)
    check_finite(result, 3 + (name == "mmp"))
    run = trainer.last_run
    c = N_PER_PAIR / (N_PER_PAIR + mu_ridge)
    policies, mus = list(run.policies), list(run.mus)
    if name == "proj":  # and its start, the uniform policy
        policies, mus = policies + trainer.policies[:1], mus + trainer.mus[:1]
    assert len(policies) == len(mus) == 3 + (name == "proj")
    for policy, mu in zip(policies, mus, strict=True):
        truth = c * occupancy(mdp, policy, gamma=c * g.gamma)
        torch.testing.assert_close(mu, truth, atol=1e-10, rtol=0)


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
