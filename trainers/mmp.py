"""MMP: maximum margin planning (Ratliff, Bagnell & Zinkevich 2006) adapted to IRL.

MMP asks the expert to beat every other policy by a margin that grows with its loss:
``min_theta (lam/2)||theta||^2 + max_pi [theta^T mu^pi + L(pi)] - theta^T mu_E``, with the loss
``L(pi)`` the discounted sum of ``l(s, a) = 1`` if s is an expert state and ``a != a_E(s)``
(else 0). Ratliff et al.'s subgradient method, one MDP solve a step:

1. loss-augmented planning: ``pi~`` optimal for ``R = theta^T xi + l``;
2. subgradient ``g = mu^{pi~} - mu_E + lam theta``;
3. ``theta <- theta - alpha_t g`` with ``alpha_t = step / sqrt(t)``.

Returns the last ``theta``; its policy is the greedy policy of ``Q*`` of ``theta^T xi`` (one more
solve). The paper leaves ``lam`` and the step open; the defaults were chosen on d=2 Garnets
(see :class:`MMPTrainer`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only (3.11's typing has them; 3.10 is supported)
    from typing_extensions import Unpack

import torch
from torch import Tensor

from lfd_torch.trainers.trajectory_matching import (
    MatchingOptions,
    MatchingProblem,
    Outcome,
    TrajectoryMatchingTrainer,
)

__all__ = ["MMPTrainer", "expert_loss_table"]


def expert_loss_table(states: Tensor, actions: Tensor, n_states: int, n_actions: int) -> Tensor:
    """``l(s, a) = 1`` if s is a state of D_E and a is not an action the expert took there."""
    expert_actions = torch.zeros(n_states, n_actions, dtype=torch.bool, device=states.device)
    expert_actions[states, actions] = True
    seen = expert_actions.any(-1, keepdim=True)
    return (seen & ~expert_actions).to(torch.float64)


class MMPTrainer(TrajectoryMatchingTrainer):
    """Subgradient MMP over :class:`TrajectoryMatchingTrainer`.

    Args:
        lam: the L2 regularisation ``lam`` of theta (default 0.01).
        step: the step constant: ``alpha_t = step / sqrt(t)`` (default 1).
        **kwargs: the :class:`TrajectoryMatchingTrainer` options.

    Defaults: on 6 d=2 Garnets (seeds 100-105, known dynamics, LSTD-mu mu_E, 10 iterations) the
    mean T over H_E in {5, 20, 100, 200} was flat within 0.02 for ``step`` in [1, 3] and ``lam``
    in [0, 0.01]; ``step`` 0.1 or 10, or ``lam`` 1, were clearly worse.
    """

    name = "mmp"

    def __init__(
        self, *, lam: float = 0.01, step: float = 1.0, **kwargs: Unpack[MatchingOptions]
    ) -> None:
        super().__init__(**kwargs)
        if lam < 0 or step <= 0:
            raise ValueError(f"need lam >= 0 and step > 0, got lam={lam}, step={step}")
        self.lam, self.step = lam, step

    def start(self, problem: MatchingProblem) -> None:
        s, a, k = problem.xi_table.shape
        expert = problem.batch.expert
        self.loss = expert_loss_table(expert.states, expert.actions, s, a)
        self.theta = torch.zeros(k, dtype=torch.float64, device=problem.xi_table.device)

    def candidate(self, t: int, problem: MatchingProblem) -> Tensor:
        return problem.reward(self.theta) + self.loss  # step 1: loss-augmented reward

    def update(self, t: int, policy: Tensor, mu: Tensor, problem: MatchingProblem) -> Tensor:
        g = mu - problem.mu_expert + self.lam * self.theta  # step 2
        self.theta = self.theta - self.step / math.sqrt(t) * g  # step 3
        return mu

    def outcome(self, problem: MatchingProblem) -> Outcome:
        return Outcome(self.theta)
