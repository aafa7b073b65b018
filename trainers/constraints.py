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

__all__ = ["RewardConstraint", "implied_reward", "L1Sparsity", "L2Reward", "StateOnlyReward"]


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


class StateOnlyReward(RewardConstraint):
    """Pushes the implied reward towards one that depends on the state only (as R_E does).

    Exact: ``mean_{s,a} |R(s, a) - mean_b R(s, b)|``. Sampled: the same deviation between the
    transitions of D_R that share a state (tabular states only).
    """

    name = "state_only_reward"

    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        r = implied_reward(score, batch, mdp)
        if mdp is not None:
            return (r - r.mean(-1, keepdim=True)).abs().mean()
        states = batch.transitions.states
        if states.dtype.is_floating_point:
            raise ValueError(
                "StateOnlyReward without a model groups transitions by state and needs integer "
                "state indices; pass the model (known dynamics) for continuous observations"
            )
        n = int(states.max()) + 1
        total = torch.zeros(n, dtype=r.dtype, device=r.device).index_add(0, states, r)
        count = torch.zeros(n, dtype=r.dtype, device=r.device).index_add(
            0, states, torch.ones_like(r)
        )
        return (r - (total / count)[states]).abs().mean()
