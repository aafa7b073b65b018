"""The fast exact paths (scipy CSR loops, lazy dense kernel) against independent references.

- the CSR feature-expectation loop gives the torch loop's occupancy bit for bit (the paper
  records depend on it: Proj's mixture weights come from these mu);
- the ``csr`` policy evaluation agrees with a dense numpy solve of ``(I - gamma P_pi) V = r``;
- policy iteration with ``csr`` evaluations, cold or warm-started, gives the greedy sets of the
  default solve and Q* to 1e-9;
- the ExactSolver's answers (policies and mu) are those of the reference computations.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_torch.envs import make_garnet
from lfd_torch.mdp import (
    TabularMDP,
    csr_matches_index_add,
    fast_method,
    policy_evaluation,
    solve,
)
from lfd_torch.occupancy import _adjoint_occupancy, exact_mean_feature_values
from lfd_torch.setpolicy import greedy_policy
from lfd_torch.solvers import ExactSolver


def _random_mdp(seed: int, s: int = 40, a: int = 3, b: int = 4, gamma: float = 0.9) -> TabularMDP:
    rng = np.random.default_rng(seed)
    ns = rng.integers(0, s, (s, a, b))
    ns[..., 1] = ns[..., 0]  # duplicate successors, as a Garnet's padding slots make
    p = rng.random((s, a, b))
    p[..., -1] *= rng.random() < 0.5  # sometimes a zero-probability slot
    p /= p.sum(-1, keepdims=True)
    return TabularMDP(ns, p, rng.normal(size=(s, a)), gamma)


def _random_policy(rng: np.random.Generator, s: int, a: int, deterministic: bool) -> torch.Tensor:
    if deterministic:
        return torch.nn.functional.one_hot(torch.as_tensor(rng.integers(0, a, s)), a).double()
    mask = torch.as_tensor(rng.random((s, a)) < 0.5)
    mask[:, 0] |= ~mask.any(-1)
    return mask.double() / mask.double().sum(-1, keepdim=True)


def _dense_values(mdp: TabularMDP, policy: torch.Tensor, reward: torch.Tensor) -> np.ndarray:
    p = mdp.dense_transitions().numpy()
    p_pi = np.einsum("sa,sat->st", policy.numpy(), p)
    r_pi = (policy.numpy() * reward.numpy()).sum(-1)
    g = float(mdp.gamma)
    return np.linalg.solve(np.eye(mdp.n_states) - g * p_pi, r_pi)


def test_csr_sums_like_index_add_here() -> None:
    # if this fails, the fast loops fall back to torch (slower, still right): report it
    assert csr_matches_index_add()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), deterministic=st.booleans(), s=st.integers(2, 60))
def test_csr_occupancy_is_the_torch_loop_bit_for_bit(
    seed: int, deterministic: bool, s: int
) -> None:
    mdp = _random_mdp(seed, s=s)
    pi = _random_policy(np.random.default_rng(seed + 1), s, 3, deterministic)
    fast = _adjoint_occupancy(mdp, pi)
    ref = _adjoint_occupancy(mdp, pi, fast=False)
    assert torch.equal(fast, ref)
    # and it is the occupancy: (I - gamma P_pi)^T y = 1/S
    p_pi = np.einsum("sa,sat->st", pi.numpy(), mdp.dense_transitions().numpy())
    want = np.linalg.solve((np.eye(s) - 0.9 * p_pi).T, np.full(s, 1.0 / s))
    np.testing.assert_allclose(fast.numpy(), want, rtol=0, atol=1e-11)


def test_csr_occupancy_on_a_d3_garnet_is_bit_exact() -> None:
    g = make_garnet(3, gamma=0.9, seed=0)
    rng = np.random.default_rng(0)
    for deterministic in (True, False):
        pi = _random_policy(rng, g.n_states, g.n_actions, deterministic)
        assert torch.equal(_adjoint_occupancy(g.mdp, pi), _adjoint_occupancy(g.mdp, pi, fast=False))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), deterministic=st.booleans())
def test_csr_evaluation_matches_a_dense_solve(seed: int, deterministic: bool) -> None:
    mdp = _random_mdp(seed)
    pi = _random_policy(np.random.default_rng(seed + 1), mdp.n_states, 3, deterministic)
    v = policy_evaluation(mdp, pi, method="csr")
    np.testing.assert_allclose(v.numpy(), _dense_values(mdp, pi, mdp.reward), rtol=0, atol=1e-10)


def test_csr_evaluation_batched_and_warm_started() -> None:
    mdps = TabularMDP.stack([_random_mdp(k) for k in range(3)])
    rng = np.random.default_rng(3)
    pi = torch.stack([_random_policy(rng, 40, 3, k % 2 == 0) for k in range(3)])
    ref = policy_evaluation(mdps, pi, method="richardson")
    cold = policy_evaluation(mdps, pi, method="csr")
    warm = policy_evaluation(mdps, pi, method="csr", x0=ref + 0.1)
    torch.testing.assert_close(cold, ref, rtol=0, atol=1e-10)
    torch.testing.assert_close(warm, ref, rtol=0, atol=1e-10)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_csr_policy_iteration_cold_and_warm_give_q_star(seed: int) -> None:
    mdp = _random_mdp(seed, s=50)
    ref = solve(mdp, method="dense")
    cold = solve(mdp, method="csr")
    warm_init = torch.as_tensor(np.random.default_rng(seed).integers(0, 3, 50))
    warm = solve(mdp, method="csr", init=warm_init)
    for sol in (cold, warm):
        torch.testing.assert_close(sol.q, ref.q, rtol=0, atol=1e-9)
        assert torch.equal(greedy_policy(sol.q), greedy_policy(ref.q))


def test_fast_method_routes() -> None:
    assert fast_method(make_garnet(3, gamma=0.9, seed=0).mdp) == "csr"
    assert fast_method(make_garnet(3, gamma=0.99, seed=0).mdp) == "auto"  # GMRES regime
    assert fast_method(_random_mdp(0)) == "auto"  # dense regime


@pytest.mark.parametrize("d", [2, 3])
def test_exact_solver_answers_are_the_reference_ones(d: int) -> None:
    g = make_garnet(d, gamma=0.9, seed=1)
    s, a = g.n_states, g.n_actions
    xi = torch.eye(s, dtype=torch.float64)[:, None, :].expand(s, a, s)
    solver = ExactSolver(g.mdp, xi)
    rng = np.random.default_rng(d)
    rewards = [torch.as_tensor(rng.normal(size=(s, a))) for _ in range(3)]
    rewards.append(rewards[-1] + 1e-3)  # a close reward: the warm start matters
    for r in rewards:
        policy = solver.solve(r)
        assert torch.equal(policy, greedy_policy(solve(g.mdp, r).q))
        mu = solver.feature_expectations(policy)
        # the same bits as the torch loop / dense solve the paper records were made with
        if resolve_iterative(g):
            ref = _adjoint_occupancy(g.mdp, policy, fast=False) @ torch.einsum(
                "sa,sak->sk", policy, xi
            )
            assert torch.equal(mu, ref)
        else:
            assert torch.equal(mu, exact_mean_feature_values(g.mdp, policy, xi))
    # the dense kernel is built only where the feature expectations use it
    assert (solver._dense_kernel is None) == resolve_iterative(g)


def resolve_iterative(g: object) -> bool:
    from lfd_torch.mdp import resolve_method

    return resolve_method(g.mdp) == "richardson"  # type: ignore[attr-defined]
