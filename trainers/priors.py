"""Reward priors aimed at transfer: rewards that should keep their meaning under new dynamics.

Every score function splits its implied reward as ``J*Q = A_Q + (Phi - gamma P Phi)`` with
``A_Q = Q - max Q`` (the advantage, 0 on the greedy actions) and the potential ``Phi = max Q``:
an advantage reward that only names the greedy actions, plus a potential-based shaping under the
source kernel ``P``. Re-optimised under another kernel ``P'`` the shaping is no longer
potential-based (it leaves ``gamma (P' - P) max Q`` behind) and the advantage keeps naming the
source's actions. The priors here are the candidates of ``docs/reward_priors.md``:

- :class:`DemoStateReward`: the reward is 0 on the states the demonstrations never visit;
- :class:`TwoDynamicsReward`: ``Q`` must imply the same reward under ``P`` and under a second,
  sampled kernel ``P2`` (same successors, new probabilities);
- :func:`shaping_split`: a shaping-aware head, ``J*Q ~ g(s) + gamma P h - h`` with a sparse
  ``g`` (L1), the state reward ``g`` kept and the shaping dropped.

Use them from the CLI as ``--constraint lfd_torch.trainers.priors:DemoStateReward:W``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from lfd_torch.data import Batch
from lfd_torch.losses import implied_reward
from lfd_torch.mdp import TabularMDP, j_star
from lfd_torch.trainers.constraints import RewardConstraint

__all__ = [
    "DemoStateReward",
    "TwoDynamicsReward",
    "resampled_kernel",
    "shaping_split",
    "state_projection",
]


class DemoStateReward(RewardConstraint):
    """``mean_{s,a} [s not in D_E] |J*Q(s, a)|``: no reward where the expert never went.

    Exact with the model (``nu`` uniform over (s, a), the undemonstrated states' terms only, the
    others counting 0); sampled, the transitions of D_R whose state D_E never visits. Built from
    the run's demonstrations (:meth:`from_problem`) or from an explicit set of states.
    """

    name = "demo_state_reward"

    def __init__(self, demo_states: Tensor | np.ndarray | list[int]) -> None:
        self.demo_states = torch.as_tensor(np.asarray(demo_states), dtype=torch.int64).unique()

    @classmethod
    def from_problem(cls, problem: Any) -> DemoStateReward:
        states = problem.expert.states
        if states.dtype.is_floating_point:
            raise ValueError("DemoStateReward needs integer states (a tabular problem)")
        return cls(states.cpu())

    def _off_demo(self, states: Tensor, n_states: int) -> Tensor:
        seen = torch.zeros(n_states, dtype=torch.bool, device=states.device)
        seen[self.demo_states.to(states.device)] = True
        return ~seen[states]

    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        r = implied_reward(score, batch, mdp)
        if mdp is not None:
            off = self._off_demo(torch.arange(mdp.n_states, device=r.device), mdp.n_states)
            return (r.abs() * off[:, None].to(r.dtype)).mean()
        states = batch.transitions.states
        if states.dtype.is_floating_point:
            raise ValueError("DemoStateReward without a model needs integer state indices")
        n = max(int(states.max()), int(self.demo_states.max())) + 1
        return (r.abs() * self._off_demo(states, n).to(r.dtype)).mean()


def resampled_kernel(mdp: TabularMDP, seed: int = 0) -> TabularMDP:
    """``P2``: the successors of ``mdp`` with new probabilities, a Dirichlet(1, ..., 1) draw over
    the successors each (s, a) can reach (its slots of positive probability); reward and
    discount kept. A pure function of ``(mdp, seed)``."""
    rng = np.random.default_rng(seed)
    probs = mdp.probs.detach().cpu().numpy()
    support = probs > 0
    draw = rng.gamma(1.0, size=probs.shape) * support
    new = draw / draw.sum(-1, keepdims=True)
    return TabularMDP(
        mdp.next_states.cpu(), new, mdp.reward.cpu(), mdp.gamma.cpu(), device=mdp.probs.device
    )


class TwoDynamicsReward(RewardConstraint):
    """``mean_{s,a} |J*_P Q - J*_{P2} Q|``: ``Q`` is the optimal Q-function of one reward under
    the learner's kernel ``P`` and under a second, sampled kernel ``P2``
    (:func:`resampled_kernel`). Equals ``gamma mean |(P - P2) max Q|``. Needs the model."""

    name = "two_dynamics_reward"

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self._cache: tuple[TabularMDP, TabularMDP] | None = None

    def second(self, mdp: TabularMDP) -> TabularMDP:
        if self._cache is None or self._cache[0] is not mdp:
            self._cache = (mdp, resampled_kernel(mdp, self.seed))
        return self._cache[1]

    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        if mdp is None:
            raise ValueError("TwoDynamicsReward compares J*Q under two kernels: it needs the model")
        q = score.table(mdp.n_states)  # type: ignore[operator]
        return (j_star(mdp, q) - j_star(self.second(mdp), q)).abs().mean()


# ------------------------------------------------------------------------ shaping-aware head
def _dense(mdp: TabularMDP) -> np.ndarray:
    """The kernel as a dense ``[S * A, S]`` matrix."""
    ns = mdp.next_states.cpu().numpy()
    pr = mdp.probs.cpu().numpy()
    s, a, _ = ns.shape
    p = np.zeros((s * a, s))
    rows = np.repeat(np.arange(s * a), ns.shape[-1])
    np.add.at(p, (rows, ns.reshape(-1)), pr.reshape(-1))
    return p


def shaping_split(
    mdp: TabularMDP, reward: Tensor | np.ndarray, *, alpha: float = 0.0, iters: int = 5000
) -> np.ndarray:
    """The state reward ``g`` of ``reward ~ g(s) + gamma (P h)(s, a) - h(s)``, shaping dropped.

    Minimises ``1/2 ||R - E g - M h||^2 + alpha_abs ||g||_1`` over ``g, h in R^S`` (``E g`` is
    ``g`` repeated over actions, ``M h = gamma P h - h``): ``h`` in closed form (a projection
    off the column space of ``M``), ``g`` by ISTA. ``alpha`` is relative to the smallest
    weight that makes ``g = 0`` (``alpha_abs = alpha * max |X^T y|``); ``alpha = 0`` is the
    least-squares split (its minimum-norm ``g``; constants are a potential's shaping too, so
    ``g`` is defined up to one). Returns ``g`` as a float64 ``[S]`` array.
    """
    r = np.asarray(reward.detach().cpu() if isinstance(reward, Tensor) else reward, np.float64)
    s, a = mdp.n_states, mdp.n_actions
    gamma = float(mdp.gamma)
    e = np.repeat(np.eye(s), a, axis=0)  # [S*A, S]: row (s, a) picks g(s)
    m = gamma * _dense(mdp) - e
    u, sv, _ = np.linalg.svd(m, full_matrices=False)
    u = u[:, sv > sv.max() * 1e-10]
    y = r.reshape(-1)
    y = y - u @ (u.T @ y)
    x = e - u @ (u.T @ e)
    if alpha <= 0:
        return np.linalg.lstsq(x, y, rcond=None)[0]
    lam = alpha * np.abs(x.T @ y).max()
    step = 1.0 / np.linalg.norm(x, 2) ** 2
    g = np.zeros(s)
    for _ in range(iters):
        z = g - step * (x.T @ (x @ g - y))
        g = np.sign(z) * np.maximum(np.abs(z) - step * lam, 0.0)
    return g


def state_projection(reward: Tensor | np.ndarray) -> np.ndarray:
    """``mean_a R(s, a)``: the state-only part of a reward table (a projection head)."""
    r = np.asarray(reward.detach().cpu() if isinstance(reward, Tensor) else reward, np.float64)
    return r.mean(-1) if r.ndim == 2 else r
