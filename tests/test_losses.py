"""Losses and constraints against hand examples and independent numpy recomputations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch import losses as L
from lfd_torch.data import Transitions
from lfd_torch.features import TabularFeatures
from lfd_torch.mdp import TabularMDP, j_star
from lfd_torch.scores import LinearScore
from lfd_torch.trainers import Batch, L1Sparsity, L2Reward, StateOnlyReward, implied_reward
from tests.conftest import random_mdp


def test_large_margin_and_its_subgradient_by_hand() -> None:
    # sample 0: Q + l = [1, 1, 3] -> 3 - Q(a_0 = 0) = 2; sample 1: [1.5, 0.5, 1] -> 1.5 - 0.5 = 1
    scores = torch.tensor([[1.0, 0.0, 2.0], [0.5, 0.5, 0.0]], requires_grad=True)
    loss = L.large_margin(scores, torch.tensor([0, 1]))
    assert loss.item() == pytest.approx(1.5)
    loss.backward()
    # d/dQ: +1/N at the maximiser of Q + l, -1/N at the expert action
    expected = torch.tensor([[-0.5, 0.0, 0.5], [0.5, -0.5, 0.0]])
    torch.testing.assert_close(scores.grad, expected)


def test_large_margin_is_zero_with_a_unit_gap() -> None:
    scores = torch.tensor([[2.0, 1.0, 0.0]])
    assert L.large_margin(scores, torch.tensor([0])).item() == 0.0
    assert L.large_margin(scores, torch.tensor([0]), margin=2.0).item() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least one expert sample"):
        L.large_margin(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long))


def _batch(rng: np.random.Generator, n_states: int, n_actions: int, n: int) -> Batch:
    s = rng.integers(0, n_states, n)
    d = Transitions.from_numpy(
        states=s,
        actions=rng.integers(0, n_actions, n),
        next_states=rng.integers(0, n_states, n),
        trajectory_ids=np.arange(n),
        steps=np.zeros(n, dtype=np.int64),
    )
    return Batch(d, d, n_actions, 0.9, n_states)


def test_sampled_penalty_equals_a_numpy_recomputation(rng: np.random.Generator) -> None:
    batch = _batch(rng, 7, 3, 40)
    score = LinearScore(TabularFeatures(7), 3)
    theta = rng.normal(size=(7, 3))
    with torch.no_grad():
        score.theta.copy_(torch.as_tensor(theta))
    d = batch.transitions.as_numpy()
    r = theta[d["states"], d["actions"]] - 0.9 * theta[d["next_states"]].max(1)
    got = L1Sparsity().penalty(score, batch, None)
    assert got.item() == pytest.approx(np.abs(r).mean(), rel=1e-12)
    assert L2Reward().penalty(score, batch, None).item() == pytest.approx((r**2).mean(), rel=1e-12)


def test_exact_penalty_equals_mean_abs_j_star_and_a_dense_numpy_one(
    rng: np.random.Generator,
) -> None:
    mdp = random_mdp(rng, 7, 3, 2)
    batch = _batch(rng, 7, 3, 5)
    score = LinearScore(TabularFeatures(7), 3)
    q = rng.normal(size=(7, 3))
    with torch.no_grad():
        score.theta.copy_(torch.as_tensor(q))
    got = L1Sparsity().penalty(score, batch, mdp).item()
    assert got == pytest.approx(j_star(mdp, torch.as_tensor(q)).abs().mean().item(), rel=1e-12)
    p = mdp.dense_transitions().numpy()
    dense = q - 0.9 * p @ q.max(1)
    assert got == pytest.approx(np.abs(dense).mean(), rel=1e-12)


def test_penalties_are_differentiable(rng: np.random.Generator) -> None:
    mdp = random_mdp(rng, 6, 2, 2)
    batch = _batch(rng, 6, 2, 20)
    score = LinearScore(TabularFeatures(6), 2)
    with torch.no_grad():
        score.theta.normal_()
    for model in (mdp, None):
        for c in (L1Sparsity(), L2Reward(), StateOnlyReward()):
            score.zero_grad()
            c.penalty(score, batch, model).backward()
            assert score.theta.grad is not None and score.theta.grad.abs().sum() > 0


def test_state_only_penalty_by_hand() -> None:
    # two transitions from state 0 with sampled rewards 1 and 3 (mean 2), one from state 1
    d = Transitions.from_numpy(
        states=np.array([0, 0, 1]),
        actions=np.array([0, 1, 0]),
        next_states=np.array([2, 2, 2]),
        trajectory_ids=np.arange(3),
        steps=np.zeros(3, dtype=np.int64),
    )
    batch = Batch(d, d, 2, 0.5, 3)
    score = LinearScore(TabularFeatures(3), 2)
    with torch.no_grad():  # Q(2, .) = 0, so r_j = Q(s_j, a_j)
        score.theta.copy_(torch.tensor([[1.0, 3.0], [5.0, 0.0], [0.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(
        implied_reward(score, batch, None), torch.tensor([1.0, 3.0, 5.0], dtype=torch.float64)
    )
    # |1 - 2| + |3 - 2| + |5 - 5| over 3
    assert StateOnlyReward().penalty(score, batch, None).item() == pytest.approx(2 / 3)
    # with the model: every action leads to state 2, where max Q = 0, so J*Q = Q over all
    # (s, a); state means 2, 2.5, 0: (|1-2| + |3-2| + |5-2.5| + |0-2.5| + 0 + 0) / 6
    mdp = TabularMDP(
        torch.full((3, 2, 1), 2), torch.ones(3, 2, 1, dtype=torch.float64), torch.zeros(3, 2), 0.5
    )
    torch.testing.assert_close(implied_reward(score, batch, mdp), score.theta.detach())
    assert StateOnlyReward().penalty(score, batch, mdp).item() == pytest.approx(7 / 6)


def test_expected_accuracy_counts_ties_fractionally() -> None:
    scores = torch.tensor([[1.0, 1.0], [2.0, 0.0], [0.0, 3.0]])
    assert L.expected_accuracy(scores, torch.tensor([0, 0, 0])) == pytest.approx((0.5 + 1 + 0) / 3)


def test_tabular_linear_score_lookup_equals_the_one_hot_product() -> None:
    """A tabular LinearScore reads row s of theta; it must equal one-hot(s) @ theta, in value and
    in gradient (the feature product is what the class documents)."""
    psi = TabularFeatures(6)
    score = LinearScore(psi, 3)
    with torch.no_grad():
        score.theta.copy_(
            torch.randn(6, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        )
    s = torch.tensor([0, 5, 2, 5])
    weights = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    out = score(s)
    (out @ weights).sum().backward()
    grad_lookup = score.theta.grad.clone()
    score.theta.grad = None
    ref = psi(s) @ score.theta
    (ref @ weights).sum().backward()
    assert torch.equal(out, ref)
    assert torch.equal(grad_lookup, score.theta.grad)


def test_state_only_pair_penalty_by_hand() -> None:
    """Pairs first: state 0 has (0, a=0) twice with r 3 and 1 (mean 2) and (0, a=1) once with
    r 6; the actions' unweighted mean at state 0 is 4, so |2 - 4| and |6 - 4|; state 1 has one
    action (deviation 0). Mean over the 3 pairs: 4 / 3. (StateOnlyReward, transition by
    transition: mean 10/3 at state 0, (1/3 + 7/3 + 8/3 + 0) / 4, also 4/3 here; the two part
    on the stochastic case below.)"""
    from lfd_torch.trainers import StateOnlyPairReward

    d = Transitions.from_numpy(
        states=np.array([0, 0, 0, 1]),
        actions=np.array([0, 0, 1, 0]),
        next_states=np.array([2, 3, 2, 2]),
        trajectory_ids=np.arange(4),
        steps=np.zeros(4, dtype=np.int64),
    )
    batch = Batch(d, d, 2, 0.5, 4)
    score = LinearScore(TabularFeatures(4), 2)
    with torch.no_grad():  # max Q(2, .) = 0 and max Q(3, .) = 4: r = 3 - 0, 3 - 2, 6 - 0, 5 - 0
        score.theta.copy_(
            torch.tensor([[3.0, 6.0], [5.0, 0.0], [0.0, 0.0], [4.0, 0.0]], dtype=torch.float64)
        )
    torch.testing.assert_close(
        implied_reward(score, batch, None), torch.tensor([3.0, 1.0, 6.0, 5.0], dtype=torch.float64)
    )
    assert StateOnlyPairReward().penalty(score, batch, None).item() == pytest.approx(4 / 3)
    assert StateOnlyReward().penalty(score, batch, None).item() == pytest.approx(4 / 3)
    # a state-only reward with stochastic successors: the pair form converges to the exact 0,
    # the per-transition form does not (the successors' spread of max Q)
    rng = np.random.default_rng(0)
    model = random_mdp(rng, n_states=6, n_actions=2, branching=3)
    state_reward = torch.tensor(rng.normal(size=(6, 1))).expand(6, 2).contiguous()
    from lfd_torch.data import sample_mdp, uniform_policy
    from lfd_torch.mdp import q_star

    mdp = TabularMDP(model.next_states, model.probs, state_reward, model.gamma)
    q = q_star(mdp, state_reward)
    score = LinearScore(TabularFeatures(6), 2)
    with torch.no_grad():
        score.theta.copy_(q)
    many = sample_mdp(mdp, uniform_policy(6, 2), n_trajectories=4000, horizon=5, rng=rng)
    batch = Batch(many, many, 2, model.gamma, 6)
    assert StateOnlyPairReward().penalty(score, batch, mdp).item() < 1e-12
    assert StateOnlyPairReward().penalty(score, batch, None).item() < 0.02
    assert StateOnlyReward().penalty(score, batch, None).item() > 0.1
