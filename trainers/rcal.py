"""RCAL: Residual Classification for Apprenticeship Learning (paper, Section IV-C).

``min_Q L(Q) + lambda ||J*Q||_{1, nu}``: large margin plus an L1 penalty on the reward the score
function implies (Theorem 2), which uses the dynamics to prefer score functions that are optimal
Q-functions of sparse rewards. With the model the penalty is the exact ``mean |J*Q|``; without it
the sampled proxy over D_R (both in :class:`~lfd_torch.trainers.constraints.L1Sparsity`). The
criterion is not convex, so RCAL starts from the Classif solution (Section IV-C).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import torch
from sklearn.tree import DecisionTreeRegressor
from torch import Tensor, nn

from lfd_torch.features import StateFeatures
from lfd_torch.mdp import TabularMDP
from lfd_torch.scores import BoostedScore, ScoreFunction
from lfd_torch.trainers.base import Batch, ConstraintWeight, FitResult, _improves
from lfd_torch.trainers.classif import ClassifTrainer
from lfd_torch.trainers.constraints import L1Sparsity, RewardConstraint

__all__ = ["RCALTrainer", "BoostedRCALTrainer"]


class RCALTrainer(ClassifTrainer):
    """Large margin + ``lam`` * L1 sparsity of ``J*Q``, warm-started from Classif.

    Args:
        lam: RCAL's lambda (paper: 0.1).
        classif_steps: steps of the Classif warm start (default: ``steps``).
        extra_constraints: further ``(constraint, weight)`` pairs, e.g. a user's own.
        warm_start: a Classif fit on the same data with the same settings (e.g. the Classif run
            of the same sweep unit): its score function is copied and the warm start is not
            rerun (this fit's ``seconds`` then leave it out).
        **kwargs: the :class:`~lfd_torch.trainers.base.Trainer` options.

    With ``lam = 0`` and no extra constraint, RCAL's criterion is Classif's: the Classif solution
    it starts from is returned unchanged.
    """

    name = "rcal"

    def __init__(
        self,
        *,
        lam: float = 0.1,
        classif_steps: int | None = None,
        extra_constraints: Sequence[tuple[RewardConstraint, ConstraintWeight]] = (),
        warm_start: FitResult | None = None,
        **kwargs: object,
    ) -> None:
        if lam < 0:
            raise ValueError(f"lam must be >= 0, got {lam}")
        if warm_start is not None and warm_start.score is None:
            raise ValueError("warm_start must be a fitted result with a score function")
        self.warm_start = warm_start
        constraints = [(L1Sparsity(), lam), *extra_constraints]
        super().__init__(constraints=constraints, **kwargs)  # type: ignore[arg-type]
        self.lam = lam
        self.classif_steps = self.steps if classif_steps is None else classif_steps
        if all(not callable(w) and w == 0 for _, w in self.constraints):
            self.steps = 0  # the criterion is Classif's: its solution is RCAL's

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module:
        self.log_offset = self.classif_steps  # RCAL's own steps follow Classif's in TensorBoard
        if self.warm_start is not None:
            warm_score = self.warm_start.score
            assert warm_score is not None  # checked in __init__
            return copy.deepcopy(warm_score)
        # the clone starts from the score given at init (its own fit copies it)
        warm = self.clone(ClassifTrainer, steps=self.classif_steps, constraints=())
        score = warm.fit(batch, mdp=mdp).score
        assert score is not None
        return score


class _PointScore(ScoreFunction):
    """Scores looked up in a ``[P, A]`` table over a fixed set of states (the boosting points),
    so the RCAL criterion and every constraint can be differentiated point by point."""

    def __init__(self, values: Tensor, position: Tensor) -> None:
        super().__init__()
        self.values, self.position, self.n_actions = values, position, values.shape[1]

    def forward(self, states: Tensor) -> Tensor:
        return self.values[self.position[states]]

    def table(self, n_states: int) -> Tensor:
        return self.values[self.position[:n_states]]


class BoostedRCALTrainer(ClassifTrainer):
    """Boosted RCAL (the RCAL paper's nonparametric form; SPEC section 7).

    Functional subgradient descent: at step t, the subgradient ``g`` of the criterion with respect
    to the scores at every (s, a) of the points (all states when the model is known; else the
    states of D_CE ∪ D_R and their successors) is fitted by a regression tree ``h_t`` on (state
    input, one-hot action), normalised to unit RMS, and ``Q <- Q - alpha_t h_t`` with
    ``alpha_t = step_scale / (t + 1)``. As linear RCAL, it first boosts the Classif criterion
    (``classif_steps``), then adds ``lam * L1Sparsity`` (and any extra constraint). The best
    iterate of each phase (a prefix of the ensemble) is kept. Tabular (integer) states only.

    Boosting is not a torch optimiser, so this trainer runs its functional loop in
    :meth:`build_score` and returns a fitted :class:`~lfd_torch.scores.BoostedScore`; it logs the
    same tags as the base loop.
    """

    name = "rcal-boosted"

    def __init__(
        self,
        *,
        features: StateFeatures,
        lam: float = 0.1,
        steps: int = 100,
        classif_steps: int | None = None,
        max_depth: int | None = 6,
        step_scale: float = 1.0,
        extra_constraints: Sequence[tuple[RewardConstraint, ConstraintWeight]] = (),
        **kwargs: object,
    ) -> None:
        if lam < 0:
            raise ValueError(f"lam must be >= 0, got {lam}")
        super().__init__(
            constraints=[(L1Sparsity(), lam), *extra_constraints],
            steps=steps,
            **kwargs,  # type: ignore[arg-type]
        )
        if self.batch_size is not None:
            raise ValueError(
                "boosted RCAL fits each tree on all its points; batch_size applies to gradient "
                "trainers only, pass batch_size=None"
            )
        self.features = features
        self.lam = lam
        self.classif_steps = steps if classif_steps is None else classif_steps
        self.max_depth = max_depth
        self.step_scale = step_scale

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module:
        if batch.n_states is None or batch.expert.states.dtype.is_floating_point:
            raise ValueError("boosted RCAL works on tabular (integer) states")
        d_r = batch.transitions
        if mdp is not None:
            points = torch.arange(batch.n_states)
        else:
            points = torch.unique(torch.cat([batch.expert.states, d_r.states, d_r.next_states]))
        position = torch.full((batch.n_states,), -1, dtype=torch.long)
        position[points] = torch.arange(len(points))
        score = BoostedScore(self.features, batch.n_actions)
        # scikit-learn trees split on float32 inputs (they cast whatever they get): cast once
        # here and skip their per-call input checks (same trees, same predictions)
        design = score.design(points).numpy().astype(np.float32)
        preds: list[Tensor] = []
        self._boost(score, design, preds, position, batch, mdp, self.classif_steps, False, 0)
        if any(callable(w) or w != 0 for _, w in self.constraints):
            self._boost(
                score, design, preds, position, batch, mdp, self.steps, True, self.classif_steps
            )
        return score

    def gradient_steps(self) -> int:
        return 0  # boosting happens in build_score: nothing is left for the torch loop

    def _boost(
        self,
        score: BoostedScore,
        design: np.ndarray,
        preds: list[Tensor],
        position: Tensor,
        batch: Batch,
        mdp: TabularMDP | None,
        n_steps: int,
        constrained: bool,
        offset: int,
    ) -> None:
        shape = (design.shape[0] // batch.n_actions, batch.n_actions)

        def current() -> Tensor:
            out = torch.zeros(shape, dtype=torch.float64)
            for step, p in zip(score.steps[: score.n_used], preds[: score.n_used], strict=True):
                out += step * p
            return out

        values = current()
        best, best_n = math.inf, score.n_used
        for t in range(n_steps + 1):
            q = values.clone().requires_grad_(True)
            point_score = _PointScore(q, position)
            if constrained:  # the base class's objective: data term + weighted constraints
                total, data, constraint = self.objective(point_score, batch, mdp, offset + t)
            else:  # the Classif warm start
                total = data = self.data_loss(point_score, batch, mdp)
                constraint = torch.zeros((), dtype=total.dtype)
            if not torch.isfinite(total):
                raise FloatingPointError(f"{self.name}: the criterion became {total.item()}")
            if _improves(total.item(), best):
                best, best_n = total.item(), score.n_used
            if t % self.log_every == 0 or t == n_steps:
                self.logger.scalars(
                    {
                        "loss/total": total.item(),
                        "loss/margin": data.item(),
                        "loss/constraint": constraint.item(),
                        **(self.penalty_scalars() if constrained else {}),
                    },
                    offset + t,
                )
            if t == n_steps:
                break
            (grad,) = torch.autograd.grad(total, q)
            rms = grad.pow(2).mean().sqrt()
            if rms.item() == 0:
                break
            target = (-grad / rms).reshape(-1).numpy()
            tree = DecisionTreeRegressor(max_depth=self.max_depth, random_state=self.seed)
            tree.fit(design, target, check_input=False)
            pred = torch.as_tensor(tree.predict(design, check_input=False)).reshape(shape)
            step = self.step_scale / (t + 1)
            del preds[score.n_used :]
            score.add(tree, step)
            preds.append(pred)
            values = values + step * pred
        score.n_used = best_n
