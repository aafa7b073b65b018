"""An independent dense numpy solver for the tests: a Garnet file's kernel as a ``[S, A, S]``
array, value iteration, the greedy set-policy and the criterion T, sharing no code with
:mod:`lfd_torch.mdp` (the tests check the library's sparse, batched solves against it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def dense(npz: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """``(P [S, A, S], R [S, A], gamma)`` of an ``mdp.npz``-format file."""
    with np.load(npz, allow_pickle=False) as f:
        ns, probs, reward, gamma = f["next_states"], f["probs"], f["reward"], float(f["gamma"])
    s, a, _ = ns.shape
    p = np.zeros((s, a, s))
    for i in range(s):
        for j in range(a):
            np.add.at(p[i, j], ns[i, j], probs[i, j])
    return p, reward, gamma


def q_star(p: np.ndarray, r: np.ndarray, gamma: float) -> np.ndarray:
    """``Q*_r`` by value iteration to a relative change of 1e-13."""
    q = np.zeros_like(r)
    for _ in range(20_000):
        new = r + gamma * p @ q.max(1)
        if np.abs(new - q).max() < 1e-13 * (1 + np.abs(new).max()):
            return new
        q = new
    raise AssertionError("value iteration did not converge")


def value(p: np.ndarray, r: np.ndarray, gamma: float, pi: np.ndarray) -> np.ndarray:
    """``V^pi`` by a direct linear solve."""
    p_pi = np.einsum("sa,sat->st", pi, p)
    return np.linalg.solve(np.eye(len(r)) - gamma * p_pi, (pi * r).sum(1))


def greedy(q: np.ndarray) -> np.ndarray:
    """The policy uniform over the greedy set of ``q`` (ties within 1e-9, relative)."""
    tol = 1e-9 * (1 + np.abs(q).max())
    best = q >= q.max(1, keepdims=True) - tol
    return best / best.sum(1, keepdims=True)


def criterion(p: np.ndarray, r: np.ndarray, gamma: float, pi: np.ndarray) -> float:
    """The paper's ``T = E|V*_E - V^pi| / E|V*_E|``."""
    v_e = q_star(p, r, gamma).max(1)
    return float(np.abs(v_e - value(p, r, gamma, pi)).mean() / np.abs(v_e).mean())


def reward_t(npz: Path, learned: np.ndarray) -> float:
    """T of a learned reward table (``[S, A]`` or ``[S]``) re-optimised on the MDP of ``npz``."""
    p, r, gamma = dense(npz)
    if learned.ndim == 1:
        learned = np.repeat(learned[:, None], r.shape[1], axis=1)
    return criterion(p, r, gamma, greedy(q_star(p, learned, gamma)))
