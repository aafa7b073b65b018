"""The exact core against hand-computed values, Theorem 2, dense numpy solves and itself."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_torch import mdp as M
from lfd_torch.mdp import TabularMDP
from tests.conftest import random_mdp


def two_state_mdp(gamma: float = 0.5) -> TabularMDP:
    """Action 0 stays, action 1 switches (deterministic); R(0, .) = 0, R(1, .) = 1."""
    next_states = torch.tensor([[[0], [1]], [[1], [0]]])
    probs = torch.ones(2, 2, 1, dtype=torch.float64)
    reward = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=torch.float64)
    return TabularMDP(next_states, probs, reward, gamma)


def test_hand_computed_optimal_values() -> None:
    # gamma = 0.5: staying in state 1 is worth 1 / (1 - 0.5) = 2; from state 0 switch once:
    # V*(0) = 0.5 * 2 = 1. Q*(0, stay) = 0.5 * 1, Q*(0, switch) = 0.5 * 2,
    # Q*(1, stay) = 1 + 0.5 * 2, Q*(1, switch) = 1 + 0.5 * 1.
    q, policy, _ = M.solve(two_state_mdp())
    expected = torch.tensor([[0.5, 1.0], [2.0, 1.5]], dtype=torch.float64)
    torch.testing.assert_close(q, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(policy, torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(M.value_iteration(two_state_mdp()), expected, rtol=0, atol=1e-9)


def test_hand_computed_inverse_bellman() -> None:
    # Q = [[1, 2], [3, 0]]: f*_Q = [2, 3];
    # J*Q(0, stay) = 1 - 0.5 * 2, J*Q(0, switch) = 2 - 0.5 * 3,
    # J*Q(1, stay) = 3 - 0.5 * 3, J*Q(1, switch) = 0 - 0.5 * 2.
    q = torch.tensor([[1.0, 2.0], [3.0, 0.0]], dtype=torch.float64)
    mdp = two_state_mdp()
    expected = torch.tensor([[0.0, 0.5], [1.5, -1.0]], dtype=torch.float64)
    torch.testing.assert_close(M.j_star(mdp, q), expected, rtol=0, atol=1e-15)
    # T*_R Q - Q = R - J*Q
    torch.testing.assert_close(M.t_star(mdp, q) - q, mdp.reward - expected, rtol=0, atol=1e-15)
    # J^pi with pi = always action 0: f^pi_Q = [1, 3]
    pi = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    expected_pi = torch.tensor([[1 - 0.5 * 1, 2 - 0.5 * 3], [3 - 0.5 * 3, 0 - 0.5 * 1]])
    torch.testing.assert_close(M.j_pi(mdp, q, pi), expected_pi.double(), rtol=0, atol=1e-15)


def test_hand_computed_uniform_policy_value() -> None:
    # Uniform policy: V0 = 0.5 (0.5 V0 + 0.5 V1), V1 = 1 + 0.5 (0.5 V1 + 0.5 V0)
    # => V1 = 3 V0 and 2.25 V0 = 1 + 0.25 V0 => V0 = 0.5, V1 = 1.5.
    uniform = torch.full((2, 2), 0.5, dtype=torch.float64)
    for method in ("dense", "gmres", "richardson"):
        v = M.policy_evaluation(two_state_mdp(), uniform, method=method)
        torch.testing.assert_close(
            v, torch.tensor([0.5, 1.5], dtype=torch.float64), atol=1e-10, rtol=0
        )


@st.composite
def mdp_and_q(draw: st.DrawFn) -> tuple[TabularMDP, torch.Tensor]:
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    s, a, b = draw(st.integers(1, 9)), draw(st.integers(1, 4)), draw(st.integers(1, 4))
    gamma = draw(st.floats(0.0, 0.99))
    mdp = random_mdp(rng, s, a, b, gamma=gamma)
    scale = draw(st.sampled_from([1e-3, 1.0, 1e3]))
    q = torch.as_tensor(rng.normal(size=(s, a)) * scale)
    return mdp, q


@settings(max_examples=60, deadline=None)
@given(mdp_and_q())
def test_theorem_2_optimal(case: tuple[TabularMDP, torch.Tensor]) -> None:
    """Theorem 2: Q*_{J*Q} = Q for every Q."""
    mdp, q = case
    q_back = M.solve(mdp, M.j_star(mdp, q)).q
    torch.testing.assert_close(q_back, q, rtol=0, atol=1e-8 * (1 + q.abs().max().item()))


@settings(max_examples=40, deadline=None)
@given(mdp_and_q(), st.integers(0, 2**31))
def test_theorem_2_policy(case: tuple[TabularMDP, torch.Tensor], seed: int) -> None:
    """Theorem 2: Q^pi_{J^pi Q} = Q for every Q and every (stochastic) policy."""
    mdp, q = case
    pi = torch.as_tensor(
        np.random.default_rng(seed).dirichlet(np.ones(mdp.n_actions), size=mdp.n_states)
    )
    q_back = M.q_pi(mdp, pi, M.j_pi(mdp, q, pi))
    torch.testing.assert_close(q_back, q, rtol=0, atol=1e-8 * (1 + q.abs().max().item()))


def dense_numpy_q_star(mdp: TabularMDP) -> np.ndarray:
    """Independent reference: value iteration to machine precision on the dense numpy kernel."""
    p = np.zeros((mdp.n_states, mdp.n_actions, mdp.n_states))
    ns, pr = mdp.next_states.numpy(), mdp.probs.numpy()
    for s in range(mdp.n_states):
        for a in range(mdp.n_actions):
            for b in range(mdp.branching):
                p[s, a, ns[s, a, b]] += pr[s, a, b]
    r, g = mdp.reward.numpy(), float(mdp.gamma)
    q = np.zeros_like(r)
    for _ in range(2000):
        q = r + g * p @ q.max(1)
    return q


def test_solve_matches_dense_numpy_and_has_tiny_residual(rng: np.random.Generator) -> None:
    mdp = random_mdp(rng, 40, 4, 3)
    q, _, _ = M.solve(mdp)
    np.testing.assert_allclose(q.numpy(), dense_numpy_q_star(mdp), rtol=0, atol=1e-9)
    assert M.bellman_residual(mdp, q).item() < 1e-10


@pytest.mark.parametrize("method", ["dense", "gmres", "richardson"])
def test_evaluation_methods_agree_on_a_large_sparse_mdp(
    rng: np.random.Generator, method: str
) -> None:
    mdp = random_mdp(rng, 600, 3, 4)  # above the dense threshold; every method, forced
    pi = torch.as_tensor(rng.dirichlet(np.ones(3), size=600))
    v_ref = np.linalg.solve(
        np.eye(600) - 0.9 * np.einsum("sa,sat->st", pi.numpy(), mdp.dense_transitions().numpy()),
        (pi * mdp.reward).sum(-1).numpy(),
    )
    v = M.policy_evaluation(mdp, pi, method=method)
    np.testing.assert_allclose(v.numpy(), v_ref, rtol=0, atol=1e-9)


def test_batched_equals_per_mdp_loop(rng: np.random.Generator) -> None:
    batch = random_mdp(rng, 30, 3, 3, batch=(5,))
    batch.gamma = torch.linspace(0.5, 0.95, 5, dtype=torch.float64)  # per-MDP discounts
    q_b, pi_b, _ = M.solve(batch)
    q_rand = torch.as_tensor(rng.normal(size=(5, 30, 3)))
    for i in range(5):
        q_i, pi_i, _ = M.solve(batch[i])
        torch.testing.assert_close(q_b[i], q_i, rtol=0, atol=1e-10)
        torch.testing.assert_close(pi_b[i], pi_i)
        torch.testing.assert_close(M.j_star(batch, q_rand)[i], M.j_star(batch[i], q_rand[i]))
    stacked = TabularMDP.stack([batch[i] for i in range(5)])
    torch.testing.assert_close(stacked.next_states, batch.next_states)
    torch.testing.assert_close(M.solve(stacked).q, q_b, rtol=0, atol=0)


@pytest.mark.parametrize(
    ("gammas", "route"), [((0.5, 0.8, 0.9), "richardson"), ((0.5, 0.9, 0.99), "gmres")]
)
def test_batched_iterative_solves_equal_dense_ones_mdp_by_mdp(
    rng: np.random.Generator, gammas: tuple[float, ...], route: str
) -> None:
    """Above the dense threshold ``auto`` takes an iterative route for the whole batch (GMRES
    once a discount exceeds 0.95); with per-MDP discounts each MDP must still get its own
    Q*, checked against a dense LU solve of that MDP alone."""
    batch = random_mdp(rng, 400, 3, 4, batch=(3,))
    batch.gamma = torch.tensor(gammas, dtype=torch.float64)
    assert M.resolve_method(batch) == route
    q_b, pi_b, _ = M.solve(batch)
    for i in range(3):
        q_i, pi_i, _ = M.solve(batch[i], method="dense")
        assert M.bellman_residual(batch[i], q_b[i]).item() < 1e-9
        torch.testing.assert_close(q_b[i], q_i, rtol=0, atol=1e-9)
        torch.testing.assert_close(pi_b[i], pi_i, rtol=0, atol=0)


def test_many_rewards_on_one_mdp(rng: np.random.Generator) -> None:
    mdp = random_mdp(rng, 20, 3, 2)
    rewards = torch.as_tensor(rng.normal(size=(4, 20, 3)))
    q_many = M.solve(mdp, rewards).q
    for k in range(4):
        torch.testing.assert_close(q_many[k], M.solve(mdp, rewards[k]).q, rtol=0, atol=1e-10)


def test_cpu_float64_is_deterministic(rng: np.random.Generator) -> None:
    mdp = random_mdp(rng, 400, 5, 5, batch=(3,))
    first, second = M.solve(mdp), M.solve(mdp)
    assert torch.equal(first.q, second.q) and torch.equal(first.policy, second.policy)


def test_ties_go_to_the_lowest_action() -> None:
    # Every action is identical: the whole action set is optimal, the policy picks action 0.
    mdp = TabularMDP(
        torch.zeros(3, 4, 1, dtype=torch.long), torch.ones(3, 4, 1), torch.ones(3, 4), 0.9
    )
    _, policy, _ = M.solve(mdp)
    assert torch.equal(policy.argmax(-1), torch.zeros(3, dtype=torch.long))


def test_dense_transitions_and_from_dense_round_trip(rng: np.random.Generator) -> None:
    mdp = random_mdp(rng, 10, 2, 3)
    dense = mdp.dense_transitions()
    assert dense.shape == (10, 2, 10)
    torch.testing.assert_close(dense.sum(-1), torch.ones(10, 2, dtype=torch.float64))
    again = TabularMDP.from_dense(dense, mdp.reward, 0.9)
    torch.testing.assert_close(M.solve(again).q, M.solve(mdp).q, rtol=0, atol=1e-10)


def test_j_star_is_differentiable(rng: np.random.Generator) -> None:
    mdp = random_mdp(rng, 8, 3, 2)
    q = torch.as_tensor(rng.normal(size=(8, 3))).requires_grad_(True)
    M.j_star(mdp, q).abs().mean().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda ns, p, r: (ns + 100, p, r), "next_states must lie in"),
        (lambda ns, p, r: (ns, p * 2, r), "must sum to 1"),
        (lambda ns, p, r: (ns, p, r[:, :1]), "reward must have shape"),
        (lambda ns, p, r: (ns, p[..., :1], r), "probs has shape"),
        (lambda ns, p, r: (ns, p, r * float("nan")), "finite"),
    ],
)
def test_invalid_tables_are_rejected(rng: np.random.Generator, change, message: str) -> None:
    base = random_mdp(rng, 5, 2, 2)
    ns, p, r = change(base.next_states, base.probs, base.reward)
    with pytest.raises(ValueError, match=message):
        TabularMDP(ns, p, r, 0.9)


def test_bad_gamma_is_rejected(rng: np.random.Generator) -> None:
    base = random_mdp(rng, 5, 2, 2)
    with pytest.raises(ValueError, match=r"gamma must lie in \[0, 1\)"):
        TabularMDP(base.next_states, base.probs, base.reward, 1.0)


def test_policy_iteration_from_any_start_reaches_the_same_q_star(rng: np.random.Generator) -> None:
    """Q* is unique: a warm start changes the number of sweeps, never the answer; starting
    from the optimal policy only confirms it; an action out of range is refused."""
    mdp = random_mdp(rng, 40, 4, 3)
    cold = M.policy_iteration(mdp)
    start = torch.as_tensor(rng.integers(0, 4, size=40))
    warm = M.policy_iteration(mdp, init=start)
    torch.testing.assert_close(warm.q, cold.q, rtol=0, atol=1e-9)
    assert torch.equal(warm.policy, cold.policy)
    again = M.policy_iteration(mdp, init=cold.policy.argmax(-1))
    torch.testing.assert_close(again.q, cold.q, rtol=0, atol=1e-9)
    assert again.iterations <= 2 < cold.iterations
    with pytest.raises(ValueError, match="actions in"):
        M.policy_iteration(mdp, init=torch.full((40,), 4))
