"""The transfer priors of lfd_torch.trainers.priors against hand computations on tiny MDPs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch import train
from lfd_torch.data import Transitions
from lfd_torch.features import TabularFeatures
from lfd_torch.mdp import TabularMDP, j_star
from lfd_torch.scores import LinearScore
from lfd_torch.trainers import Batch
from lfd_torch.trainers.priors import (
    DemoStateReward,
    TwoDynamicsReward,
    resampled_kernel,
    shaping_split,
    state_projection,
)

GAMMA = 0.9


def tiny_mdp(s: int = 4, a: int = 3, b: int = 3, seed: int = 0) -> tuple[TabularMDP, np.ndarray]:
    """A random MDP with ``b`` distinct successors per (s, a), and its dense ``[S, A, S]`` P."""
    rng = np.random.default_rng(seed)
    ns = np.stack([rng.permutation(s)[:b] for _ in range(s * a)]).reshape(s, a, b)
    pr = rng.dirichlet(np.ones(b), size=(s, a))
    dense = np.zeros((s, a, s))
    for i in range(s):
        for j in range(a):
            dense[i, j, ns[i, j]] = pr[i, j]
    return TabularMDP(ns, pr, np.zeros((s, a)), GAMMA), dense


def score_with(q: np.ndarray) -> LinearScore:
    score = LinearScore(TabularFeatures(q.shape[0]), q.shape[1])
    with torch.no_grad():
        score.theta.copy_(torch.as_tensor(q))
    return score


def batch_of(states, actions, next_states, n_states: int, n_actions: int) -> Batch:
    t = Transitions(
        torch.tensor(states),
        torch.tensor(actions),
        torch.tensor(next_states),
        torch.zeros(len(states), dtype=torch.int64),
        torch.arange(len(states)),
        torch.zeros(len(states), dtype=torch.bool),
        torch.zeros(len(states), dtype=torch.bool),
    )
    return Batch(t, t, n_actions, GAMMA, n_states)


def hand_j_star(dense: np.ndarray, q: np.ndarray) -> np.ndarray:
    return q - GAMMA * dense @ q.max(1)


def test_demo_state_reward_exact_matches_hand_computation():
    mdp, dense = tiny_mdp()
    q = np.random.default_rng(1).normal(size=(4, 3))
    batch = batch_of([0, 2, 2], [1, 0, 0], [2, 2, 3], 4, 3)
    got = DemoStateReward([0, 2]).penalty(score_with(q), batch, mdp)
    r = hand_j_star(dense, q)
    want = (np.abs(r[[1, 3]]).sum()) / r.size  # states 1 and 3 never demonstrated
    assert float(got.detach()) == pytest.approx(want, rel=1e-12)


def test_demo_state_reward_sampled_matches_hand_computation():
    q = np.random.default_rng(2).normal(size=(4, 3))
    s, a, s2 = [0, 1, 3, 1], [2, 0, 1, 1], [1, 3, 0, 2]
    batch = batch_of(s, a, s2, 4, 3)
    got = DemoStateReward([1]).penalty(score_with(q), batch, None)
    r = np.array([q[i, j] - GAMMA * q[k].max() for i, j, k in zip(s, a, s2, strict=True)])
    want = np.abs(r[[0, 2]]).sum() / len(r)  # the transitions from states 0 and 3
    assert float(got.detach()) == pytest.approx(want, rel=1e-12)


def test_resampled_kernel_keeps_successors_and_changes_probabilities():
    mdp, _ = tiny_mdp()
    p2 = resampled_kernel(mdp, seed=3)
    assert torch.equal(p2.next_states, mdp.next_states)
    assert torch.allclose(p2.probs.sum(-1), torch.ones(4, 3, dtype=torch.float64))
    assert ((p2.probs > 0) == (mdp.probs > 0)).all()
    assert (p2.probs - mdp.probs).abs().max() > 0.05
    assert torch.equal(resampled_kernel(mdp, seed=3).probs, p2.probs)  # a function of the seed


def test_two_dynamics_penalty_and_gradient():
    mdp, dense = tiny_mdp()
    q = np.random.default_rng(4).normal(size=(4, 3))
    prior = TwoDynamicsReward(seed=5)
    dense2 = np.zeros_like(dense)
    p2 = prior.second(mdp)
    for i in range(4):
        for j in range(3):
            np.add.at(dense2[i, j], p2.next_states[i, j].numpy(), p2.probs[i, j].numpy())
    score = score_with(q)
    batch = batch_of([0], [0], [1], 4, 3)
    got = prior.penalty(score, batch, mdp)
    want = np.abs(GAMMA * (dense - dense2) @ q.max(1)).mean()
    assert float(got.detach()) == pytest.approx(want, rel=1e-12)
    got.backward()
    grad = score.theta.grad.numpy()
    eps = 1e-6
    for i, j in [(0, 0), (1, 2), (3, 1), (2, int(q[2].argmax()))]:
        up, down = q.copy(), q.copy()
        up[i, j] += eps
        down[i, j] -= eps
        fd = (
            np.abs(GAMMA * (dense - dense2) @ up.max(1)).mean()
            - np.abs(GAMMA * (dense - dense2) @ down.max(1)).mean()
        ) / (2 * eps)
        assert grad[i, j] == pytest.approx(fd, abs=1e-7)
    with pytest.raises(ValueError, match="needs the model"):
        prior.penalty(score, batch, None)


def test_j_star_is_an_advantage_plus_a_potential_shaping():
    """The decomposition docs/reward_priors.md rests on: J*Q = (Q - max Q) + (V - gamma P V)."""
    mdp, dense = tiny_mdp()
    q = np.random.default_rng(6).normal(size=(4, 3))
    v = q.max(1)
    got = j_star(mdp, torch.as_tensor(q)).numpy()
    assert np.allclose(got, (q - v[:, None]) + (v[:, None] - GAMMA * dense @ v), atol=1e-12)


def shaped(seed: int) -> tuple[TabularMDP, np.ndarray, np.ndarray]:
    """``R = r_E(s) + gamma P phi - phi`` with a sparse ``r_E`` on an 8-state MDP."""
    mdp, dense = tiny_mdp(s=8, a=3, b=3, seed=seed)
    r_e = np.zeros(8)
    r_e[[2, 5]] = [1.0, 0.5]
    phi = np.random.default_rng(seed + 100).normal(size=8)
    reward = r_e[:, None] + GAMMA * dense @ phi - phi[:, None]
    return mdp, reward, r_e


@pytest.mark.parametrize("seed", [0, 1])
def test_least_squares_split_recovers_the_state_reward_up_to_a_constant(seed):
    mdp, reward, r_e = shaped(seed)
    g = shaping_split(mdp, reward)
    assert np.ptp(g - r_e) < 1e-8


@pytest.mark.parametrize("seed", [0, 1])
def test_l1_split_recovers_the_sparse_state_reward(seed):
    mdp, reward, r_e = shaped(seed)
    g = shaping_split(mdp, reward, alpha=1e-3, iters=20000)
    assert np.abs(g - r_e).max() < 1e-2
    assert np.abs(g[r_e == 0]).max() < 1e-2


def test_state_projection_is_the_mean_over_actions():
    r = np.array([[1.0, 3.0], [0.0, -2.0]])
    assert np.array_equal(state_projection(r), [2.0, -1.0])
    assert np.array_equal(state_projection(np.array([4.0, 5.0])), [4.0, 5.0])


def test_cli_builds_demo_state_reward_from_the_run_demonstrations():
    cfg = train.parse_config(
        [
            "--constraint",
            "lfd_torch.trainers.priors:DemoStateReward:2.5",
            "--expert-horizon",
            "10",
            "--nonexpert-trajectories",
            "10",
        ]
    )
    problem = train.make_problem(cfg)
    [(prior, weight)] = train.parse_constraints(cfg, problem)
    assert weight == 2.5 and isinstance(prior, DemoStateReward)
    assert torch.equal(prior.demo_states, problem.expert.states.unique())
