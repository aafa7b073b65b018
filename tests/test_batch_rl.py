"""LSTD-mu and Monte-Carlo feature expectations against the exact ones computed with the model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch.batch_rl import exact_feature_expectations, lstd_mu, monte_carlo_mu
from lfd_torch.data import Transitions, sample_mdp
from lfd_torch.envs import make_garnet
from lfd_torch.features import StateActionFeatures, TabularFeatures
from lfd_torch.mdp import q_pi
from tests.conftest import random_mdp


@pytest.fixture(scope="module")
def garnet():
    return make_garnet(2, seed=0)


def _state_xi(psi: TabularFeatures):
    return lambda s, a: psi(s)


def test_exact_feature_expectations_are_q_functions_of_each_feature(
    rng: np.random.Generator,
) -> None:
    # mu^pi[..., j] is Q^pi of the reward xi[..., j]: check against q_pi, feature by feature;
    # and mu^pi(rho) (the adjoint route) is mean_s sum_a pi(a|s) Q^pi_{xi_j}(s, a)
    from lfd_torch.batch_rl import exact_mean_feature_values

    mdp = random_mdp(rng, 15, 3, 2)
    pi = torch.as_tensor(rng.dirichlet(np.ones(3), size=15))
    xi = torch.as_tensor(rng.normal(size=(15, 3, 4)))
    mu = exact_feature_expectations(mdp, pi, xi)
    q = [q_pi(mdp, pi, xi[..., j]) for j in range(4)]
    for j in range(4):
        torch.testing.assert_close(mu[..., j], q[j], rtol=0, atol=1e-10)
    want = torch.stack([(pi * q[j]).sum(-1).mean() for j in range(4)])
    torch.testing.assert_close(exact_mean_feature_values(mdp, pi, xi), want, rtol=0, atol=1e-10)


def test_lstd_mu_converges_to_the_exact_expert_feature_expectations(garnet) -> None:
    psi = TabularFeatures(100)
    phi = StateActionFeatures(psi, 5)
    xi_table = psi.all_states()[:, None, :].expand(100, 5, 100)
    exact = exact_feature_expectations(garnet.mdp, garnet.expert_policy, xi_table)
    s, a = torch.arange(100), garnet.expert_actions
    errors = []
    for n_traj in (200, 1000):
        d = sample_mdp(
            garnet.mdp,
            garnet.expert_policy,
            n_trajectories=n_traj,
            horizon=50,
            rng=0,
            start_states=np.arange(100).repeat(n_traj // 100),
        )
        est = lstd_mu(d, phi, _state_xi(psi), 0.9)(s, a)
        rel = (est - exact[s, a]).abs().sum(-1) / exact[s, a].abs().sum(-1)
        visits = torch.bincount(d.states, minlength=100)
        errors.append((rel.mean().item(), rel[visits >= 100].max().item()))
    # With the tabular basis LSTD-mu is the certainty-equivalence estimate: its error falls like
    # 1/sqrt(visits). Measured (seed 0): mean relative L1 error 0.155 -> 0.068 from 10k to 50k
    # transitions, and 0.085 at the states visited >= 100 times; the ridge 0.1 is negligible
    # against such counts. The bounds leave room for a factor ~1.5 of the expected 1/sqrt(5).
    assert errors[1][0] < 0.8 * errors[0][0]
    assert errors[1][0] < 0.1
    assert errors[1][1] < 0.15


def test_monte_carlo_agrees_with_the_exact_expectation(garnet) -> None:
    psi = TabularFeatures(100)
    xi_table = psi.all_states()[:, None, :].expand(100, 5, 100)
    exact = exact_feature_expectations(garnet.mdp, garnet.expert_policy, xi_table)
    n = 2000
    d = sample_mdp(
        garnet.mdp,
        garnet.expert_policy,
        n_trajectories=n,
        horizon=150,
        rng=1,
        start_states=np.full(n, 7),
    )
    sums = monte_carlo_mu(d, _state_xi(psi), 0.9)[d.steps == 0]  # [n, 100]
    target = exact[7, garnet.expert_actions[7]]
    # one-hot features: every discounted sum adds up to sum_t 0.9^t = 10 (less 0.9^150 * 10)
    torch.testing.assert_close(sums.sum(-1), torch.full((n,), 10 * (1 - 0.9**150)).double())
    # projections on fixed directions (the expert's value among them) average many features, so
    # the central limit theorem applies: each within 4 standard errors (truncation < 1e-5)
    directions = torch.cat(
        [
            garnet.mdp.reward[:, :1].T,
            torch.as_tensor(np.random.default_rng(3).normal(size=(3, 100))),
        ]
    )
    proj, proj_exact = sums @ directions.T, directions @ target
    se = proj.std(0) / np.sqrt(n)
    assert bool(((proj.mean(0) - proj_exact).abs() <= 4 * se + 1e-5).all())


def test_monte_carlo_sums_by_hand() -> None:
    # one trajectory of three steps with scalar features 1, 2, 4, gamma = 0.5:
    # returns 1 + 0.5 * 2 + 0.25 * 4 = 3, 2 + 0.5 * 4 = 4, 4; a second trajectory of one step: 8
    d = Transitions.from_numpy(
        states=np.array([0, 1, 2, 3]),
        actions=np.zeros(4, dtype=np.int64),
        next_states=np.array([1, 2, 3, 3]),
        trajectory_ids=np.array([0, 0, 0, 1]),
        steps=np.array([0, 1, 2, 0]),
    )
    values = torch.tensor([1.0, 2.0, 4.0, 8.0], dtype=torch.float64)
    out = monte_carlo_mu(d, lambda s, a: values[s].unsqueeze(-1), 0.5)
    torch.testing.assert_close(out.squeeze(-1), torch.tensor([3.0, 4.0, 4.0, 8.0]).double())


def test_on_policy_lstd_needs_two_step_trajectories() -> None:
    d = Transitions.from_numpy(
        states=np.array([0]),
        actions=np.array([0]),
        next_states=np.array([1]),
        trajectory_ids=np.array([0]),
        steps=np.array([0]),
    )
    psi = TabularFeatures(2)
    with pytest.raises(ValueError, match="at least two transitions"):
        lstd_mu(d, StateActionFeatures(psi, 1), _state_xi(psi), 0.9)


@pytest.mark.parametrize("route", ["woodbury", "direct"])
@pytest.mark.parametrize("basis", ["tabular", "rbf"])
def test_lspi_equals_the_plain_lstdq_iteration(garnet, basis: str, route: str, monkeypatch) -> None:
    """lspi reuses F^T F, the next-state aggregates and (Woodbury route) the low-rank factors
    across iterations: it must give the iterates of LSTDQ + greedy improvement computed from
    scratch."""
    from lfd_torch.batch_rl import LSPIResult, SampleSystem, lspi, lstdq

    if route == "direct":
        monkeypatch.setattr(SampleSystem, "low_rank", property(lambda self: False))
    from lfd_torch.data import uniform_policy
    from lfd_torch.features import RBFFeatures

    d = sample_mdp(garnet.mdp, garnet.expert_policy, n_trajectories=5, horizon=20, rng=0)
    d = d + sample_mdp(garnet.mdp, uniform_policy(100, 5), n_trajectories=200, horizon=5, rng=1)
    psi = TabularFeatures(100) if basis == "tabular" else RBFFeatures(garnet.coords)
    phi, r = StateActionFeatures(psi, 5), garnet.mdp.reward[d.states, d.actions]
    assert SampleSystem.of(d, phi).low_rank == (route == "woodbury")
    # iterate k of lspi must be one plain LSTDQ step from the greedy policy of iterate k - 1
    # (compared step by step, so a rounding-level tie in a greedy set cannot compound)
    prev = LSPIResult(torch.zeros(phi.dim, dtype=torch.float64), phi, 0, False)
    f = phi(d.states, d.actions)
    for k in range(1, 6):
        fast = lspi(d, phi, r, 0.9, max_iter=k, tol=0.0)
        probs = prev.greedy_probs(d.next_states)
        step = lstdq(d, phi, r, 0.9, probs)
        # the same matrix summed in another order (F^T F - gamma F^T G against F^T (F - gamma
        # G)): they agree to the rounding the solve amplifies, cond(A) * eps * |w|
        g = phi.expected(d.next_states, probs)
        a_mat = f.T @ (f - 0.9 * g) + 1e-2 * torch.eye(phi.dim, dtype=torch.float64)
        bound = 10 * torch.linalg.cond(a_mat).item() * 2.2e-16 * step.abs().max().item()
        torch.testing.assert_close(fast.w, step, rtol=0, atol=max(bound, 1e-12))
        prev = fast


@pytest.mark.parametrize("basis", ["tabular", "rbf"])
@pytest.mark.parametrize("n_ne", [3, 200])  # few samples: per-action path; many: aggregated
def test_sample_system_solves_the_dense_lstd_system(garnet, basis: str, n_ne: int) -> None:
    """SampleSystem's block-structured F^T F, F^T G_pi and active set give the solution of the
    dense system (F^T (F - gamma G) + ridge I) x = F^T y over the whole basis, for a policy
    given state by state and for per-sample next actions."""
    from lfd_torch.batch_rl import SampleSystem
    from lfd_torch.data import uniform_policy
    from lfd_torch.features import RBFFeatures

    d = sample_mdp(garnet.mdp, uniform_policy(100, 5), n_trajectories=n_ne, horizon=5, rng=3)
    psi = TabularFeatures(100) if basis == "tabular" else RBFFeatures(garnet.coords)
    phi = StateActionFeatures(psi, 5)
    system = SampleSystem.of(d, phi)
    assert system.aggregated == (n_ne == 200)
    rng = torch.Generator().manual_seed(0)
    pi = torch.rand(100, 5, generator=rng, dtype=torch.float64)
    pi = pi / pi.sum(-1, keepdim=True)
    y = torch.randn(len(d), 3, generator=rng, dtype=torch.float64)
    f = phi(d.states, d.actions)
    eye = torch.eye(phi.dim, dtype=torch.float64)
    for per_sample in (False, True):
        probs_n = (
            pi[d.next_states]
            if not per_sample
            else torch.nn.functional.one_hot(torch.randint(0, 5, (len(d),), generator=rng), 5).to(
                torch.float64
            )
        )
        g = phi.expected(d.next_states, probs_n)
        dense = torch.linalg.solve(f.T @ (f - 0.9 * g) + 0.1 * eye, f.T @ y)
        probs = probs_n if per_sample else pi[system.next_states_unique]
        fast = system.solve(probs, system.ft(y), 0.9, 0.1, per_sample=per_sample)
        torch.testing.assert_close(fast, dense, rtol=1e-9, atol=1e-11)
        if not per_sample:
            # the Woodbury route (rank U of the distinct next states) solves the same system
            assert system.low_rank
            low = system.solve_low_rank(probs, y, 0.9, 0.1)
            torch.testing.assert_close(low, dense, rtol=1e-9, atol=1e-11)


def _dense_lstd(phi, s, a, s2, probs_n, y, gamma=0.9, ridge=0.1):
    f = phi(s, a).to(torch.float64)
    g = phi.expected(s2, probs_n).to(torch.float64)
    eye = torch.eye(phi.dim, dtype=torch.float64)
    return torch.linalg.solve(f.T @ (f - gamma * g) + ridge * eye, f.T @ y)


@pytest.mark.parametrize("case", ["untaken-action", "observations", "rbf-indices"])
def test_sample_system_edge_cases_solve_the_dense_system(case: str) -> None:
    """An action no sample takes (an empty block), float observation states (distinct rows by
    torch.unique(dim=0)) and RBF features of indices: every route solves the dense system."""
    from lfd_torch.batch_rl import SampleSystem
    from lfd_torch.features import ObservationFeatures, RBFFeatures

    gen = torch.Generator().manual_seed(0)
    n_a = 4
    if case == "untaken-action":
        phi = StateActionFeatures(TabularFeatures(12), n_a)
        s, a = torch.randint(0, 6, (40,), generator=gen), torch.randint(0, 3, (40,), generator=gen)
        s2 = torch.randint(0, 12, (40,), generator=gen)
    elif case == "observations":
        phi = StateActionFeatures(ObservationFeatures(3), n_a)
        obs = torch.randn(5, 3, dtype=torch.float64, generator=gen)
        s = obs[torch.randint(0, 5, (60,), generator=gen)]
        s2 = obs[torch.randint(0, 5, (60,), generator=gen)]
        a = torch.randint(0, n_a, (60,), generator=gen)
    else:
        coords = np.stack(np.unravel_index(np.arange(16), (4, 4)), -1)
        phi = StateActionFeatures(RBFFeatures(coords), n_a)
        s, s2 = (
            torch.randint(0, 16, (30,), generator=gen),
            torch.randint(0, 16, (30,), generator=gen),
        )
        a = torch.randint(0, 2, (30,), generator=gen)

    def pi(x: torch.Tensor) -> torch.Tensor:  # a policy that is a function of the state
        key = x.sum(-1, keepdim=True) if x.dtype.is_floating_point else x.unsqueeze(-1).double()
        return torch.softmax(torch.sin(key * torch.arange(1, n_a + 1)), -1)

    system = SampleSystem(phi, s, a, s2)
    y = torch.randn(len(s), 2, dtype=torch.float64, generator=gen)
    want = _dense_lstd(phi, s, a, s2, pi(s2), y)
    u = system.next_states_unique
    torch.testing.assert_close(system.solve(pi(u), system.ft(y), 0.9, 0.1), want)
    torch.testing.assert_close(system.solve_low_rank(pi(u), y, 0.9, 0.1), want)
    torch.testing.assert_close(system.solve(pi(s2), system.ft(y), 0.9, 0.1, per_sample=True), want)


def test_lstd_refuses_a_zero_ridge_and_a_system_of_other_data(garnet) -> None:
    from lfd_torch.batch_rl import SampleSystem, lspi
    from lfd_torch.data import uniform_policy

    d = sample_mdp(garnet.mdp, uniform_policy(100, 5), n_trajectories=20, horizon=5, rng=0)
    phi = StateActionFeatures(TabularFeatures(100), 5)
    r = torch.ones(len(d), dtype=torch.float64)
    with pytest.raises(ValueError, match="ridge > 0"):
        lspi(d, phi, r, 0.9, ridge=0.0)
    with pytest.raises(ValueError, match="ridge > 0"):
        lstd_mu(d, phi, _state_xi(phi.psi), 0.9, ridge=0.0)
    other = SampleSystem.of(d + d, phi)
    with pytest.raises(ValueError, match="built on 200 transitions"):
        lspi(d, phi, r, 0.9, system=other)


def test_mean_feature_values_above_256_states_use_the_adjoint_fixed_point() -> None:
    """d=3 (1,000 states, gamma 0.9): the sparse adjoint iteration gives the mean of the
    dense per-feature values (k = 1,000 right-hand sides) to 1e-11."""
    from lfd_torch.batch_rl import exact_feature_values, exact_mean_feature_values
    from lfd_torch.mdp import resolve_method

    g = make_garnet(3, seed=2)
    assert resolve_method(g.mdp) == "richardson"
    xi = TabularFeatures(g.n_states).all_states().unsqueeze(1).expand(-1, g.n_actions, -1)
    for pi in (g.expert_policy.to(torch.float64), torch.full((1000, 5), 0.2, dtype=torch.float64)):
        want = exact_feature_values(g.mdp, pi, xi).mean(0)
        torch.testing.assert_close(
            exact_mean_feature_values(g.mdp, pi, xi), want, rtol=0, atol=1e-11
        )
