"""Classif: score-based imitation by large-margin classification (paper, Section IV-C).

The data term is ``L(Q) = (1/N_E) sum_i [max_a (Q(s_i, a) + l(s_i, a, a_i)) - Q(s_i, a_i)]`` on the
expert pairs D_CE; the policy is the greedy set of Q. With a linear score over a basis and the
normalised subgradient schedule this is the authors' Classif baseline.
"""

from __future__ import annotations

from torch import Tensor, nn

from lfd_torch.losses import large_margin
from lfd_torch.mdp import TabularMDP
from lfd_torch.trainers.base import Batch, GradientTrainer

__all__ = ["ClassifTrainer"]


class ClassifTrainer(GradientTrainer):
    """Large-margin classification of the expert's actions by a score function."""

    name = "classif"

    def data_loss(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        expert = batch.expert
        return large_margin(score(expert.states), expert.actions, self.margin)
