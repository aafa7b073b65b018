"""MWAL: multiplicative weights apprenticeship learning (Syed & Schapire 2008, Algorithm 1).

A game between the learner (policies) and an adversary (reward weights ``w`` on the simplex over
the k reward features); the adversary plays Freund & Schapire's multiplicative weights:

1. ``beta = 1 / (1 + sqrt(2 ln k / T))``, ``W^(1)(i) = 1``;
2. for t = 1..T: ``w^(t) = W^(t) / sum W^(t)``; ``pi^(t)`` optimal for ``R = w^(t)T xi``;
   ``mu^(t) = mu(pi^(t))``; ``G(i) = ((1 - gamma)(mu^(t)_i - mu_E,i) + 2) / 4``;
   ``W^(t+1)(i) = W^(t)(i) beta^G(i)`` (features where the learner beats the expert lose weight);
3. return the mixture of ``pi^(1..T)`` with weights 1/T.

``G`` lies in [0, 1] (what the analysis needs) because the features lie in [0, 1], so
``(1 - gamma) mu`` does too: checked, with an error that says how to fix the basis. The reward
returned is the average ``w`` (SPEC 7).

Without the model, ``mu`` is an off-policy LSTD-mu estimate, which can leave that range, at
times by orders of magnitude (a figure-10 Garnet gave ``|mu| ~ 2.5e5`` at step 8, ``G ~ -6,300``
to ``2,500``). ``beta^G`` then overflows or underflows every weight, and ``W / sum W`` would be
NaN. From the step where the product ``W beta^G`` is no longer finite with a positive finite
sum, the same weights are kept as logarithms, ``log W <- log W + G log beta`` and ``w =
softmax(log W)``: the same multiplicative update, computed where it does not overflow. Until
then (always with the model) the product form runs as before.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from lfd_torch.trainers.trajectory_matching import (
    MatchingProblem,
    Outcome,
    TrajectoryMatchingTrainer,
)

__all__ = ["MWALTrainer"]


class MWALTrainer(TrajectoryMatchingTrainer):
    """Syed & Schapire's MWAL over :class:`TrajectoryMatchingTrainer`."""

    name = "mwal"

    def start(self, problem: MatchingProblem) -> None:
        lo, hi = float(problem.xi_table.min()), float(problem.xi_table.max())
        if lo < 0 or hi > 1:
            raise ValueError(
                f"MWAL needs reward features in [0, 1] (Syed & Schapire 2008), got values in "
                f"[{lo:.3g}, {hi:.3g}]; use a tabular or RBF basis, or rescale the features to "
                "(psi - min) / (max - min)"
            )
        k = problem.xi_table.shape[-1]
        # step 1; k = 1 gives beta = 1 (nothing to learn: a single feature)
        self.beta = 1.0 / (1.0 + math.sqrt(2.0 * math.log(k) / self.n_iterations))
        self.big_w = torch.ones(k, dtype=torch.float64, device=problem.xi_table.device)
        self.log_w: Tensor | None = None  # log W once the product form over/underflows
        self.ws: list[Tensor] = []
        self.policies: list[Tensor] = []
        self.mu_sum = torch.zeros_like(self.big_w)

    def candidate(self, t: int, problem: MatchingProblem) -> Tensor:
        if self.log_w is None:
            w = self.big_w / self.big_w.sum()  # step 2: a point of the simplex
        else:
            w = torch.softmax(self.log_w, 0)
        self.ws.append(w)
        return problem.reward(w)

    def update(self, t: int, policy: Tensor, mu: Tensor, problem: MatchingProblem) -> Tensor:
        if not bool(torch.isfinite(mu).all()):
            raise FloatingPointError(
                f"{self.name}: the feature expectations of step {t} are not finite (without the "
                "model, LSTD-mu diverged on these data); raise mu_ridge"
            )
        g = ((1 - problem.gamma) * (mu - problem.mu_expert) + 2) / 4
        if self.log_w is None:
            new = self.big_w * self.beta**g
            total = float(new.sum())
            if bool(torch.isfinite(new).all()) and 0 < total < math.inf:
                self.big_w = new
            else:  # the estimate left [0, 1/(1 - gamma)] far enough to over/underflow
                self.log_w = torch.log(self.big_w) + g * math.log(self.beta)
        else:
            self.log_w = self.log_w + g * math.log(self.beta)
        self.policies.append(policy)
        self.mu_sum = self.mu_sum + mu
        return self.mu_sum / t  # mu of the mixture of pi^(1..t)

    def outcome(self, problem: MatchingProblem) -> Outcome:
        n = len(self.policies)
        weights = torch.full((n,), 1.0 / n, dtype=torch.float64, device=self.big_w.device)
        return Outcome(torch.stack(self.ws).mean(0), weights, torch.stack(self.policies))
