"""The criterion T (SPEC section 6) against dense numpy solves and hand-computed statistics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch import evaluation as E
from lfd_torch import mdp as M
from lfd_torch.mdp import TabularMDP
from tests.conftest import random_mdp


def garnet_like(rng: np.random.Generator, batch: tuple[int, ...] = ()) -> TabularMDP:
    """A random MDP with a sparse 0/1 state reward, as a Garnet has (positive V_E)."""
    base = random_mdp(rng, 30, 4, 3, batch=batch)
    reward = np.zeros((*batch, 30, 4))
    reward[..., rng.choice(30, 3, replace=False), :] = 1.0
    return base.with_reward(torch.as_tensor(reward))


def dense_value(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    p = mdp.dense_transitions().numpy()
    p_pi = np.einsum("sa,sat->st", policy, p)
    r_pi = (policy * mdp.reward.numpy()).sum(-1)
    return np.linalg.solve(np.eye(mdp.n_states) - float(mdp.gamma) * p_pi, r_pi)


def test_expert_scores_zero(rng: np.random.Generator) -> None:
    mdp = garnet_like(rng)
    assert E.normalized_error(mdp, M.solve(mdp).policy).item() == pytest.approx(0, abs=1e-12)
    assert E.normalized_error_of_reward(mdp, mdp.reward).item() == pytest.approx(0, abs=1e-12)


def test_uniform_policy_matches_a_dense_numpy_solve(rng: np.random.Generator) -> None:
    mdp = garnet_like(rng)
    uniform = np.full((30, 4), 0.25)
    q = mdp.reward.numpy().copy()
    for _ in range(3000):  # V* by dense value iteration, independent of lfd_torch's solvers
        q = mdp.reward.numpy() + float(mdp.gamma) * mdp.dense_transitions().numpy() @ q.max(1)
    v_e, v_u = q.max(1), dense_value(mdp, uniform)
    expected = np.abs(v_e - v_u).mean() / np.abs(v_e).mean()
    got = E.normalized_error(mdp, torch.as_tensor(uniform)).item()
    assert got == pytest.approx(expected, rel=1e-10)
    assert 0 < got < 1
    # A trivial reward makes every action optimal: it scores exactly as the uniform policy.
    zero = E.normalized_error_of_reward(mdp, torch.zeros(30, 4, dtype=torch.float64)).item()
    assert zero == pytest.approx(expected, rel=1e-10)


def test_batched_criterion_equals_the_loop(rng: np.random.Generator) -> None:
    mdp = garnet_like(rng, batch=(4,))
    policies = torch.as_tensor(rng.dirichlet(np.ones(4), size=(4, 30)))
    t = E.normalized_error(mdp, policies)
    rewards = torch.as_tensor(rng.normal(size=(4, 30, 4)))
    t_r = E.normalized_error_of_reward(mdp, rewards)
    for i in range(4):
        assert t[i].item() == pytest.approx(
            E.normalized_error(mdp[i], policies[i]).item(), rel=1e-10
        )
        assert t_r[i].item() == pytest.approx(
            E.normalized_error_of_reward(mdp[i], rewards[i]).item(), rel=1e-10
        )


def test_invalid_inputs_are_rejected(rng: np.random.Generator) -> None:
    mdp = garnet_like(rng)
    with pytest.raises(ValueError, match="rows sum to 1"):
        E.normalized_error(mdp, torch.full((30, 4), 0.5, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN or inf"):
        E.normalized_error_of_reward(mdp, torch.full((30, 4), float("nan"), dtype=torch.float64))


def test_per_garnet_stats_by_hand() -> None:
    # Garnet 0: T = 1, 3 (mean 2, the paper's std ((1/2)(1 + 1))^(1/2) = 1); Garnet 1: T = 2, 2
    # (std 0): std_A = (1 + 0) / 2
    mean, std = E.per_garnet_stats(np.array([[1.0, 3.0], [2.0, 2.0]]))
    assert mean == pytest.approx(2.0)
    assert std == pytest.approx(0.5)
    assert E.per_garnet_stats(np.array([[0.5], [1.5]])) == (1.0, 0.0)
    with pytest.raises(ValueError, match="n_garnets, n_datasets"):
        E.per_garnet_stats(np.array([1.0, 2.0]))


@pytest.mark.parametrize("seed", [0, 1])
def test_the_evaluators_fast_t_above_the_dense_limit_matches_a_dense_solve(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Above 256 states the Evaluator evaluates V^pi by the CSR sweeps: its T of a policy and
    of a reward agrees with torch's sweeps (``auto``) to rounding and with a dense numpy
    solve to the evaluation tolerance."""
    from lfd_torch.train import Evaluator

    calls = []
    csr = M._csr_richardson

    def counted(*args, **kwargs):  # the CSR sweeps, counted
        calls.append(1)
        return csr(*args, **kwargs)

    monkeypatch.setattr(M, "_csr_richardson", counted)
    rng = np.random.default_rng(seed)
    mdp = random_mdp(rng, n_states=300, n_actions=4, branching=3)
    evaluator = Evaluator(mdp)
    assert evaluator.method == "csr" and M.resolve_method(mdp) == "richardson"
    pi = torch.as_tensor(rng.dirichlet(np.ones(4), size=300))
    p, r, gamma = mdp.dense_transitions().numpy(), mdp.reward.numpy(), float(mdp.gamma)
    q = r.copy()
    for _ in range(3000):  # V* by dense value iteration, independent of lfd_torch's solvers
        q = r + gamma * p @ q.max(1)
    v_e = q.max(1)
    v_pi = np.linalg.solve(
        np.eye(300) - gamma * np.einsum("sa,sat->st", pi.numpy(), p), (pi.numpy() * r).sum(1)
    )
    expected = np.abs(v_e - v_pi).mean() / np.abs(v_e).mean()
    got = evaluator.policy(pi)["T"]
    assert len(calls) == 1  # the evaluator's V^pi came from the CSR sweeps
    assert got == pytest.approx(expected, rel=1e-9)
    assert abs(got - float(E.normalized_error(mdp, pi))) <= 1e-14
    assert len(calls) == 1  # auto: torch's sweeps
    reward = torch.as_tensor(rng.standard_normal((300, 4)))
    start = len(calls)
    t_reward = evaluator.reward(reward)
    fast_calls = len(calls) - start
    start = len(calls)
    assert abs(t_reward - float(E.normalized_error_of_reward(mdp, reward))) <= 1e-14
    # both solve the reward by policy iteration over the CSR sweeps; the evaluator evaluates
    # the greedy policy by them too, auto by torch's
    assert fast_calls == len(calls) - start + 1
