"""Episodic data: terminal transitions have no successor value (SPEC section 10).

Every sampled Bellman quantity uses ``Q(s, a) - gamma (1 - terminated) max_b Q(s', b)``: RCAL's
sampled ``|J*Q|``, CSI's regression targets and LSTD on data. The checks are hand computations
on tiny data sets; a truncated (time-limit) transition keeps its successor value.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from lfd_torch.batch_rl import lstd_mu, lstdq
from lfd_torch.data import DataError, Transitions, sample_env
from lfd_torch.features import StateActionFeatures, TabularFeatures
from lfd_torch.losses import sampled_bellman_residual
from lfd_torch.trainers import Batch, L1Sparsity, implied_reward
from lfd_torch.trainers.csi import csi_targets


class TableScore(nn.Module):
    """Q as a fixed table over integer states (a hand-set score function)."""

    def __init__(self, table: list[list[float]]) -> None:
        super().__init__()
        self.q = nn.Parameter(torch.tensor(table, dtype=torch.float64))

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.q[states]


def _episodes(terminated: list[bool], truncated: list[bool] | None = None) -> Transitions:
    """Three transitions of one trajectory: 0 -a0-> 1 -a1-> 2 -a0-> 0."""
    n = len(terminated)
    return Transitions.from_numpy(
        states=np.array([0, 1, 2])[:n],
        actions=np.array([0, 1, 0])[:n],
        next_states=np.array([1, 2, 0])[:n],
        trajectory_ids=np.zeros(n, dtype=np.int64),
        steps=np.arange(n),
        terminated=np.array(terminated),
        truncated=np.array(truncated if truncated is not None else [False] * n),
    )


Q = [[1.0, 2.0], [3.0, 0.5], [-1.0, 4.0]]  # max_b Q(s, b) = 2, 3, 4


def test_the_sampled_residual_masks_terminal_successors_by_hand() -> None:
    q_sa = torch.tensor([1.0, 2.0, -3.0])
    next_scores = torch.tensor([[3.0, 1.0], [5.0, 4.0], [0.0, 2.0]])
    terminated = torch.tensor([False, True, False])
    r = sampled_bellman_residual(q_sa, next_scores, 0.5, terminated)
    # 1 - 0.5 * 3, 2 - 0 (terminal), -3 - 0.5 * 2
    assert r.tolist() == [-0.5, 2.0, -4.0]
    # without flags: the unmasked formula, bit for bit
    assert sampled_bellman_residual(q_sa, next_scores, 0.5).tolist() == [-0.5, 2.0 - 2.5, -4.0]


def test_rcal_penalty_without_the_model_masks_the_terminal_transition() -> None:
    data = _episodes([False, False, True], [False, False, False])
    batch = Batch(data, data, n_actions=2, gamma=0.9, n_states=3)
    score = TableScore(Q)
    r = implied_reward(score, batch, None)
    # Q(0,0) - 0.9 max Q(1) = 1 - 2.7; Q(1,1) - 0.9 max Q(2) = 0.5 - 3.6; Q(2,0) - 0 = -1
    expected = torch.tensor([1.0 - 0.9 * 3.0, 0.5 - 0.9 * 4.0, -1.0], dtype=torch.float64)
    torch.testing.assert_close(r, expected, rtol=0, atol=1e-15)
    penalty = L1Sparsity().penalty(score, batch, None)
    torch.testing.assert_close(penalty, expected.abs().mean(), rtol=0, atol=1e-15)


def test_truncation_is_not_terminal() -> None:
    data = _episodes([False, False, False], [False, False, True])
    batch = Batch(data, data, n_actions=2, gamma=0.9, n_states=3)
    r = implied_reward(TableScore(Q), batch, None)
    assert r[-1].item() == pytest.approx(-1.0 - 0.9 * 2.0, abs=1e-15)  # s' = 0 keeps its value


def test_csi_targets_mask_terminal_successors_and_keep_the_heuristic() -> None:
    data = _episodes([False, True], [False, False])
    batch = Batch(data, data, n_actions=2, gamma=0.5, n_states=3)
    states, actions, targets = csi_targets(TableScore(Q), batch, heuristic=True)
    # D_R: 1 - 0.5 * 3 = -0.5 and 0.5 - 0 = 0.5 (terminal); heuristic: r_min - 1 = -1.5 at the
    # expert states' other actions (0, 1) and (1, 0)
    assert targets.tolist() == [-0.5, 0.5, -1.5, -1.5]
    assert states.tolist() == [0, 1, 0, 1]
    assert actions.tolist() == [0, 1, 1, 0]


def _phi(n_states: int = 1, n_actions: int = 1) -> StateActionFeatures:
    return StateActionFeatures(TabularFeatures(n_states), n_actions)


def _loop(n: int, terminated: bool) -> Transitions:
    """n one-step episodes 0 -> 0 with one action; each terminal or not."""
    return Transitions.from_numpy(
        states=np.zeros(n, dtype=np.int64),
        actions=np.zeros(n, dtype=np.int64),
        next_states=np.zeros(n, dtype=np.int64),
        trajectory_ids=np.arange(n),
        steps=np.zeros(n, dtype=np.int64),
        terminated=np.full(n, terminated),
    )


@pytest.mark.parametrize("on_policy", [True, False])
def test_lstd_mu_on_terminal_data_by_hand(on_policy: bool) -> None:
    """One state, one action, xi = 1: A = N (1 - gamma (1 - t)), B = N, so Omega = N / (A + ridge):
    about 1 when every transition is terminal, about 1 / (1 - gamma) when none is."""
    n, gamma, ridge = 40, 0.9, 0.1
    phi = _phi()

    def xi(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.ones(len(s), 1, dtype=torch.float64)

    policy = None if on_policy else (lambda s: torch.ones(len(s), 1, dtype=torch.float64))
    terminal = lstd_mu(_loop(n, True), phi, xi, gamma, policy=policy, ridge=ridge)
    assert terminal.omega.flatten().tolist() == pytest.approx([n / (n + ridge)], abs=1e-12)
    if not on_policy:  # on-policy LSTD-mu needs a next action, which one-step episodes lack
        alive = lstd_mu(_loop(n, False), phi, xi, gamma, policy=policy, ridge=ridge)
        expected = n / (n * (1 - gamma) + ridge)
        assert alive.omega.flatten().tolist() == pytest.approx([expected], abs=1e-12)


def test_lstd_mu_keeps_a_trajectory_whose_last_transition_is_terminal() -> None:
    """On-policy: 0 -> 1 (not terminal, a' = the next step's action) then 1 -> terminal; tabular
    one action. mu(1) = xi = 1 (terminal), mu(0) = 1 + gamma mu(1) = 1.9 (ridge -> 0)."""
    data = Transitions.from_numpy(
        states=np.array([0, 1] * 50),
        actions=np.zeros(100, dtype=np.int64),
        next_states=np.array([1, 1] * 50),
        trajectory_ids=np.repeat(np.arange(50), 2),
        steps=np.tile([0, 1], 50),
        terminated=np.tile([False, True], 50),
    )

    def xi(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.ones(len(s), 1, dtype=torch.float64)

    mu = lstd_mu(data, _phi(2), xi, 0.9, ridge=1e-9)
    assert mu.omega.flatten().tolist() == pytest.approx([1.9, 1.0], abs=1e-6)


def test_lstdq_masks_terminal_successors() -> None:
    """Reward 1 on every transition, one state and action: Q = 1 when s' is terminal."""
    n, gamma = 30, 0.9
    data = _loop(n, True)
    w = lstdq(data, _phi(), torch.ones(n), gamma, torch.ones(n, 1), ridge=1e-9)
    assert w.tolist() == pytest.approx([1.0], abs=1e-6)
    w = lstdq(_loop(n, False), _phi(), torch.ones(n), gamma, torch.ones(n, 1), ridge=1e-9)
    assert w.tolist() == pytest.approx([1.0 / (1.0 - gamma)], abs=1e-5)


# --------------------------------------------------------------------------- data files
def test_files_without_flags_load_as_never_terminating(tmp_path) -> None:
    data = _episodes([False, False, True], [False, False, False])
    arrays = {k: v for k, v in data.as_numpy().items() if k not in ("terminated", "truncated")}
    path = tmp_path / "old.npz"
    np.savez_compressed(path, **arrays)
    loaded = Transitions.load(path)
    assert not loaded.terminated.any() and not loaded.truncated.any()
    assert loaded.terminated.dtype == torch.bool and loaded.terminated.shape == (3,)
    # a file with them keeps them
    data.save(tmp_path / "new.npz")
    assert Transitions.load(tmp_path / "new.npz").terminated.tolist() == [False, False, True]


@pytest.mark.parametrize(
    ("terminated", "match"),
    [
        (np.array([False, True]), r"different lengths .*terminated=2"),
        (np.array([0, 0, 1]), "terminated must be a bool flag per transition, got int64"),
        (np.array([0, 0, 1], dtype=np.uint8), "must be a bool flag per transition, got uint8"),
        (np.array([0.0, 0.0, 1.0]), "terminated must be a bool"),
        (np.zeros((3, 1), dtype=bool), r"terminated must be 1-D \[N\]"),
    ],
)
def test_bad_flags_are_refused(terminated: np.ndarray, match: str, tmp_path) -> None:
    arrays = _episodes([False, False, False]).as_numpy()
    arrays["terminated"] = terminated
    with pytest.raises(DataError, match=match):
        Transitions.from_numpy(**arrays)
    path = tmp_path / "bad.npz"
    np.savez_compressed(path, **arrays)
    with pytest.raises(DataError, match=match):
        Transitions.load(path)


def test_flags_survive_concat_and_to() -> None:
    a = _episodes([False, True])
    b = _episodes([False, False, False], [False, False, True])
    both = (a + b).to("cpu")
    assert both.terminated.tolist() == [False, True, False, False, False]
    assert both.truncated.tolist() == [False, False, False, False, True]
    assert both.has_terminals and not b.has_terminals


def test_sample_env_records_termination_and_truncation() -> None:
    gymnasium = pytest.importorskip("gymnasium")
    env = gymnasium.make("CartPole-v1")
    data = sample_env(env, lambda obs, rng: 0, n_trajectories=3, horizon=200, rng=0)
    # always pushing left ends every CartPole episode by termination well before 200 steps
    last = torch.stack([data.steps[data.trajectory_ids == i].max() for i in range(3)])
    ends = data.steps == last[data.trajectory_ids]
    assert data.terminated.tolist() == ends.tolist()
    assert not data.truncated.any()
    short = sample_env(env, lambda obs, rng: 0, n_trajectories=2, horizon=3, rng=0)
    # stopping at the horizon is a time limit: truncated, not terminated
    assert short.truncated.tolist() == [False, False, True] * 2
    assert not short.terminated.any()
