"""Reward constraints as plug-in objects (imitation's regularizers habit).

A constraint looks at the reward a score function implies, ``R = J*Q`` (Theorem 2), and returns a
scalar penalty. With the model it uses the exact ``J*Q`` over all (s, a); without it, the sampled
``r_j = Q(s_j, a_j) - gamma (1 - terminated_j) max_b Q(s'_j, b)`` over the transitions D_R.
RCAL is "large margin + :class:`L1Sparsity`". Add a constraint by subclassing
:class:`RewardConstraint`: one method.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor, nn

from lfd_torch.data import Batch
from lfd_torch.losses import implied_reward
from lfd_torch.mdp import TabularMDP

__all__ = [
    "RewardConstraint",
    "implied_reward",
    "L1Sparsity",
    "L2Reward",
    "StateOnlyReward",
    "StateOnlyPairReward",
]


class RewardConstraint(ABC):
    """``penalty(score, batch, mdp_or_None) -> scalar``; a trainer adds ``weight * penalty``."""

    name: str = "constraint"

    @abstractmethod
    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor: ...


class L1Sparsity(RewardConstraint):
    """RCAL's ``||J*Q||_{1, nu}``: exact mean over (s, a) (nu uniform), or the sampled proxy."""

    name = "l1_sparsity"

    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        return implied_reward(score, batch, mdp).abs().mean()


class L2Reward(RewardConstraint):
    """``mean (J*Q)^2``: small rewards, a smooth alternative to the L1 sparsity."""

    name = "l2_reward"

    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        return implied_reward(score, batch, mdp).pow(2).mean()


def _exact_state_only(r: Tensor) -> Tensor:
    """``mean_{s,a} |R(s, a) - mean_b R(s, b)|`` of an ``[S, A]`` reward."""
    return (r - r.mean(-1, keepdim=True)).abs().mean()


def _state_indices(batch: Batch, who: str, grouping: str) -> Tensor:
    """D_R's integer states, which a sampled state-only penalty groups by; ``ValueError`` for
    continuous observations."""
    states = batch.transitions.states
    if states.dtype.is_floating_point:
        raise ValueError(
            f"{who} without a model groups transitions {grouping} and needs integer state "
            "indices; pass the model (known dynamics) for continuous observations"
        )
    return states


def _sum_and_count(values: Tensor, groups: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """The sum of ``values`` and their number in each of ``n`` groups (``groups`` indexes them)."""
    zeros = torch.zeros(n, dtype=values.dtype, device=values.device)
    return zeros.index_add(0, groups, values), zeros.index_add(0, groups, torch.ones_like(values))


class StateOnlyReward(RewardConstraint):
    """Pushes the implied reward towards one that depends on the state only (as R_E does).

    Exact: ``mean_{s,a} |R(s, a) - mean_b R(s, b)|``. Sampled: the same deviation between the
    transitions of D_R that share a state (tabular states only).
    """

    name = "state_only_reward"

    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        r = implied_reward(score, batch, mdp)
        if mdp is not None:
            return _exact_state_only(r)
        states = _state_indices(batch, "StateOnlyReward", "by state")
        total, count = _sum_and_count(r, states, int(states.max()) + 1)
        return (r - (total / count)[states]).abs().mean()


class StateOnlyPairReward(RewardConstraint):
    """The state-only prior with the sampled ``J*Q`` averaged over each (s, a) first.

    Exact: :class:`StateOnlyReward`'s ``mean_{s,a} |R(s, a) - mean_b R(s, b)|``. Sampled: the
    ``r_j`` of D_R averaged over the transitions of each pair (s, a) it holds, an estimate of
    ``J*Q(s, a)``; then the mean over those pairs of ``|mean_sa - mean over the actions seen at
    s|`` (each action once, whatever its count). :class:`StateOnlyReward` compares every
    transition with the mean over its state's transitions, which also holds the spread of
    ``max_b Q(s', b)`` over one pair's successors and does not vanish on a state-only reward;
    this form's expectation does, up to the noise of few samples a pair. Tabular states only.
    """

    name = "state_only_pairs"

    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        r = implied_reward(score, batch, mdp)
        if mdp is not None:
            return _exact_state_only(r)
        states = _state_indices(batch, "StateOnlyPairReward", "by state and action")
        actions = batch.transitions.actions
        n_s, n_a = int(states.max()) + 1, batch.n_actions
        total, count = _sum_and_count(r, states * n_a + actions, n_s * n_a)
        seen = (count > 0).view(n_s, n_a)
        mean_sa = (total / count.clamp(min=1)).view(n_s, n_a)
        per_state = (mean_sa * seen).sum(1) / seen.sum(1).clamp(min=1)
        return (mean_sa - per_state[:, None]).abs()[seen].mean()
