"""MDP solvers of the trajectory-matching family: exact, and LSPI / LSTD-mu from samples.

The sample-based checks use data "built directly": every (s, a) of a d=2 Garnet appears exactly
``N_PER_PAIR`` times, with successors in proportions ``round(N_PER_PAIR * P)``. The data's empirical
model is then exactly a Garnet whose probabilities are rounded to multiples of 1/N_PER_PAIR (a
valid MDP in its own right), so sampling noise is out of the picture and what remains is the
ridge, whose effect has a closed form: with n samples of a pair, LSTDQ's row reads
``(n + ridge) Q(s, a) = n (r + gamma P V)``, i.e. Q is exact for the reward ``c r`` and the
discount ``c gamma``, ``c = n / (n + ridge)``; LSTD-mu likewise for the features ``c xi``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch.batch_rl import RewardFeatures, exact_feature_expectations, lstd_mu
from lfd_torch.data import Transitions, uniform_policy
from lfd_torch.envs import make_garnet
from lfd_torch.features import StateActionFeatures, TabularFeatures
from lfd_torch.mdp import TabularMDP, policy_evaluation, solve
from lfd_torch.setpolicy import greedy_policy
from lfd_torch.solvers import ExactSolver, LSPISolver, Solver, mean_feature_expectation

N_PER_PAIR = 5


def exact_count_data(seed: int = 0, n: int = N_PER_PAIR) -> tuple[TabularMDP, Transitions]:
    """The rounded Garnet and data whose empirical model it is exactly (see the module doc)."""
    g = make_garnet(2, seed=seed)
    p = g.mdp.probs.numpy() * n
    counts = np.floor(p)
    # largest remainder: the missing units go to the slots with the largest fractional parts
    missing = (n - counts.sum(-1, keepdims=True)).astype(int)
    rank = np.argsort(np.argsort(-(p - counts), axis=-1, kind="stable"), axis=-1)
    counts = (counts + (rank < missing)).astype(int)
    mdp = TabularMDP(g.mdp.next_states, counts / n, g.mdp.reward, g.gamma)
    s, a, b = np.nonzero(counts)
    reps = counts[s, a, b]
    s, a, b = np.repeat(s, reps), np.repeat(a, reps), np.repeat(b, reps)
    nxt = g.mdp.next_states.numpy()[s, a, b]
    ids = np.arange(len(s))
    data = Transitions.from_numpy(
        states=s, actions=a, next_states=nxt, trajectory_ids=ids, steps=np.zeros_like(ids)
    )
    return mdp, data


def scaled(mdp: TabularMDP, c: float) -> TabularMDP:
    """The same dynamics with the discount ``c gamma`` (the ridge's equivalent model)."""
    return TabularMDP(mdp.next_states, mdp.probs, mdp.reward, c * float(mdp.gamma))


@pytest.fixture(scope="module")
def problem() -> tuple[TabularMDP, Transitions, StateActionFeatures]:
    mdp, data = exact_count_data()
    return mdp, data, StateActionFeatures(TabularFeatures(mdp.n_states), mdp.n_actions)


def state_xi(phi: StateActionFeatures) -> RewardFeatures:
    return lambda s, a: phi.psi(s)


def test_exact_count_data_is_the_rounded_model(problem) -> None:
    mdp, data, _ = problem
    counts = torch.zeros(mdp.n_states, mdp.n_actions, mdp.n_states, dtype=torch.float64)
    counts.index_put_(
        (data.states, data.actions, data.next_states),
        torch.ones(len(data), dtype=torch.float64),
        accumulate=True,
    )
    torch.testing.assert_close(counts / N_PER_PAIR, mdp.dense_transitions(), atol=1e-12, rtol=0)


def test_exact_solver_is_solve(rng: np.random.Generator) -> None:
    g = make_garnet(2, seed=3)
    xi = TabularFeatures(g.n_states).all_states().unsqueeze(1).expand(-1, g.n_actions, -1)
    solver = ExactSolver(g.mdp, xi)
    assert isinstance(solver, Solver)
    for reward in (g.mdp.reward, torch.as_tensor(rng.normal(size=(g.n_states, g.n_actions)))):
        ref = solve(g.mdp, reward)
        torch.testing.assert_close(solver.q(reward), ref.q, atol=0, rtol=0)
        policy = solver.solve(reward)
        torch.testing.assert_close(policy, greedy_policy(ref.q))
        # without ties the uniform-over-greedy policy is solve's deterministic one
        single = policy.max(-1).values == 1
        assert single.float().mean() > 0.9
        torch.testing.assert_close(policy[single], ref.policy[single])
    assert solver.calls == 2
    # mu_k(rho) = E_rho V^pi of the reward xi_k: an independent route through policy_evaluation
    pi = torch.as_tensor(rng.dirichlet(np.ones(g.n_actions), size=g.n_states))
    by_values = policy_evaluation(g.mdp, pi, xi.permute(2, 0, 1).contiguous()).mean(-1)
    torch.testing.assert_close(solver.feature_expectations(pi), by_values, atol=1e-10, rtol=0)


@pytest.mark.parametrize("d", [2, 3])  # dense evaluation (bitwise) and iterative (to 1e-9)
def test_exact_solver_warm_starts_give_the_cold_solutions(d: int) -> None:
    """The solver starts each policy iteration from its last solution; over a sequence of
    close rewards (as Proj, MWAL, MMP make) every answer is the cold solve's."""
    g = make_garnet(d, seed=1)
    xi = TabularFeatures(g.n_states).all_states().unsqueeze(1).expand(-1, g.n_actions, -1)
    solver = ExactSolver(g.mdp, xi)
    gen = torch.Generator().manual_seed(0)
    reward = g.mdp.reward.clone()
    for _ in range(4):
        reward = reward + 0.05 * torch.randn(reward.shape, generator=gen, dtype=torch.float64)
        cold = solve(g.mdp, reward)
        tol = 0.0 if d == 2 else 1e-9
        torch.testing.assert_close(solver.q(reward), cold.q, atol=tol, rtol=0)
        assert torch.equal(solver.solve(reward), greedy_policy(cold.q))


def test_exact_solver_takes_a_reward_function() -> None:
    g = make_garnet(2, seed=1)
    xi = TabularFeatures(g.n_states).all_states().unsqueeze(1).expand(-1, g.n_actions, -1)
    theta = torch.linspace(-1, 1, g.n_states, dtype=torch.float64)
    solver = ExactSolver(g.mdp, xi)
    torch.testing.assert_close(solver.q(lambda s, a: theta[s]), solver.q(xi @ theta))
    with pytest.raises(ValueError, match=r"\[S, A\]"):
        solver.q(theta)


@pytest.mark.parametrize("which", ["expert", "random"])
def test_lspi_tabular_full_coverage_is_optimal(problem, which: str) -> None:
    mdp, data, phi = problem
    gen = np.random.default_rng(7)
    reward = mdp.reward if which == "expert" else torch.as_tensor(gen.normal(size=(100, 5)))
    ridge = 1e-2
    solver = LSPISolver(data, phi, float(mdp.gamma), state_xi(phi), ridge=ridge)
    q = solver.q(reward)
    assert solver.last is not None and solver.last.converged
    # LSPI on these data is policy iteration in the ridge's equivalent model (module doc)
    c = N_PER_PAIR / (N_PER_PAIR + ridge)
    q_equiv = solve(scaled(mdp, c), c * reward).q
    torch.testing.assert_close(q, q_equiv, atol=1e-8, rtol=0)
    # against the ridge-free optimum: if LSPI prefers b to an optimal a* at s, then
    # Q*(s, a*) - Q*(s, b) <= 2 ||Q - Q*||_inf, so only such near-ties may differ
    ref = solve(mdp, reward)
    delta = float((q - ref.q).abs().max())
    picked = greedy_policy(q).argmax(-1)
    gap = ref.q.amax(-1) - ref.q.gather(-1, picked[:, None]).squeeze(-1)
    differ = gap > 1e-12
    assert bool((gap[differ] <= 2 * delta).all())
    # measured: delta = 0.128 (R_E, max |Q*| = 7.2) and 0.316 (random reward, max |Q*| =
    # 16.4): about (1 - c) / (1 - gamma) = 2% of the values; no state differs for either reward
    assert int(differ.sum()) == 0
    assert delta < 0.03 * float(ref.q.abs().max())


def test_lspi_solver_reward_at_samples(problem) -> None:
    mdp, data, phi = problem
    theta = torch.linspace(0, 1, 100, dtype=torch.float64)
    xi_table = phi.psi.all_states().unsqueeze(1).expand(-1, 5, -1)
    solver = LSPISolver(data, phi, 0.9, state_xi(phi))
    by_table = solver.rewards_at_samples(xi_table @ theta)
    torch.testing.assert_close(by_table, solver.rewards_at_samples(lambda s, a: theta[s]))
    torch.testing.assert_close(by_table, theta[data.states])


@pytest.mark.parametrize("ridge", [1e-3, 0.1])
def test_off_policy_lstd_mu_full_coverage(problem, ridge: float) -> None:
    mdp, data, phi = problem
    gen = np.random.default_rng(0)
    xi = state_xi(phi)
    xi_table = phi.psi.all_states().unsqueeze(1).expand(-1, 5, -1)
    all_states = torch.arange(100)
    c = N_PER_PAIR / (N_PER_PAIR + ridge)
    policies = {
        "uniform": uniform_policy(100, 5),
        "optimal": solve(mdp).policy,
        "random": torch.as_tensor(gen.dirichlet(np.ones(5), size=100)),
    }
    solver = LSPISolver(data, phi, float(mdp.gamma), xi, mu_ridge=ridge)
    for pi in policies.values():
        mu = lstd_mu(data, phi, xi, float(mdp.gamma), policy=lambda s, p=pi: p[s], ridge=ridge)
        mu_hat = mu(all_states)  # [S, A, k]
        # exact in the ridge's equivalent model: features c xi, discount c gamma
        equiv = exact_feature_expectations(scaled(mdp, c), pi, c * xi_table)
        torch.testing.assert_close(mu_hat, equiv, atol=1e-10, rtol=0)
        # against the truth: mu - mu_hat = sum_t (1 - c^(t+1)) gamma^t P^t xi >= 0 and, as the
        # tabular xi sums to one, its sum over k is 1/(1-gamma) - c/(1 - c gamma) exactly
        truth = exact_feature_expectations(mdp, pi, xi_table)
        err = truth - mu_hat
        bias = 1 / (1 - float(mdp.gamma)) - c / (1 - c * float(mdp.gamma))
        assert float(err.min()) > -1e-10
        torch.testing.assert_close(err.sum(-1), torch.full((100, 5), bias, dtype=torch.float64))
        # the solver's mu^pi(rho) is the rho-mean of that estimate
        torch.testing.assert_close(
            solver.feature_expectations(pi), mean_feature_expectation(pi, mu_hat)
        )
    # the bias (L1 over features, per pair) is then 0.020 at ridge 1e-3, vanishing with the
    # ridge, and 1.67 (17% of 1/(1-gamma) = 10) at the SPEC's 0.1 with 5 samples a pair
