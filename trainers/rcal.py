"""RCAL: Residual Classification for Apprenticeship Learning (paper, Section IV-C).

``min_Q L(Q) + lambda ||J*Q||_{1, nu}``: large margin plus an L1 penalty on the reward the score
function implies (Theorem 2), which uses the dynamics to prefer score functions that are optimal
Q-functions of sparse rewards. With the model the penalty is the exact ``mean |J*Q|``; without it
the sampled proxy over D_R (both in :class:`~trainers.constraints.L1Sparsity`). The criterion is
not convex, so RCAL starts from the Classif solution (Section IV-C).
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from lfd_torch.mdp import TabularMDP
from trainers.base import Batch
from trainers.classif import ClassifTrainer
from trainers.constraints import L1Sparsity, RewardConstraint

__all__ = ["RCALTrainer"]


class RCALTrainer(ClassifTrainer):
    """Large margin + ``lam`` * L1 sparsity of ``J*Q``, warm-started from Classif.

    Args:
        lam: RCAL's lambda (paper: 0.1).
        classif_steps: steps of the Classif warm start (default: ``steps``).
        extra_constraints: further ``(constraint, weight)`` pairs, e.g. a user's own.
        **kwargs: the :class:`~trainers.base.Trainer` options.

    With ``lam = 0`` and no extra constraint, RCAL's criterion is Classif's: the Classif solution
    it starts from is returned unchanged.
    """

    name = "rcal"

    def __init__(
        self,
        *,
        lam: float = 0.1,
        classif_steps: int | None = None,
        extra_constraints: Sequence[tuple[RewardConstraint, float]] = (),
        **kwargs: object,
    ) -> None:
        if lam < 0:
            raise ValueError(f"lam must be >= 0, got {lam}")
        constraints = [(L1Sparsity(), lam), *extra_constraints]
        super().__init__(constraints=constraints, **kwargs)  # type: ignore[arg-type]
        self.lam = lam
        self.classif_steps = self.steps if classif_steps is None else classif_steps
        if all(w == 0 for _, w in self.constraints):
            self.steps = 0  # the criterion is Classif's: its solution is RCAL's

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module:
        warm = ClassifTrainer(
            score=super().build_score(batch, mdp),
            steps=self.classif_steps,
            optimizer=self.optimizer,  # type: ignore[arg-type]
            lr=self.lr,
            margin=self.margin,
            patience=self.patience,
            seed=self.seed,
            device=self.device,
            logger=self.logger,
            progress=self.progress,
            log_every=self.log_every,
        )
        score = warm.fit(batch, mdp=mdp).score
        assert score is not None
        self.log_offset = self.classif_steps  # RCAL's own steps follow Classif's in TensorBoard
        return score
