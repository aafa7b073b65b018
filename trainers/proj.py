"""Proj: apprenticeship learning via IRL, projection version (Abbeel & Ng 2004, Section 3.1).

The steps of the paper, with ``mu_bar`` the projection point (a convex combination of the
iterates' feature expectations, whose weights ``lambda`` make the mixture policy):

1. pick a policy ``pi^(0)`` (here: the uniform policy), ``mu_bar^(0) = mu^(0)``;
2. ``w^(i) = mu_E - mu_bar^(i-1)``, ``t^(i) = ||w^(i)||``;
3. (stop if ``t^(i) <= eps``: not used, the loop makes exactly ``n_iterations`` solves);
4. ``pi^(i)`` optimal for ``R = w^(i)T xi``; 5. ``mu^(i) = mu(pi^(i))``;
6. ``mu_bar^(i)``: the orthogonal projection of ``mu_E`` on the line through ``mu_bar^(i-1)`` and
   ``mu^(i)`` (kept on the segment, so that ``lambda`` stays a mixture).

Returns (SPEC 7) the reward ``w^(i)`` of the iteration with the smallest ``||mu_E - mu_bar^(i)||``
and the mixture with that iteration's weights ``lambda``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lfd_torch.data import uniform_policy
from lfd_torch.trainers.trajectory_matching import (
    MatchingProblem,
    Outcome,
    TrajectoryMatchingTrainer,
)

__all__ = ["ProjTrainer"]


class ProjTrainer(TrajectoryMatchingTrainer):
    """Abbeel & Ng's projection algorithm over :class:`TrajectoryMatchingTrainer`."""

    name = "proj"

    def start(self, problem: MatchingProblem) -> None:
        # step 1: pi^(0) = uniform (a fixed choice of "some policy": deterministic runs)
        s, a, _ = problem.xi_table.shape
        pi0 = uniform_policy(s, a, device=problem.xi_table.device)
        self.mu_bar = problem.solver.feature_expectations(pi0)
        self.policies, self.mus = [pi0], [self.mu_bar]
        self.lam = torch.ones(1, dtype=torch.float64, device=self.mu_bar.device)
        self.best: tuple[float, Tensor, Tensor] | None = None  # (gap, w, lambda)

    def candidate(self, t: int, problem: MatchingProblem) -> Tensor:
        self.w = problem.mu_expert - self.mu_bar  # step 2
        return problem.reward(self.w)  # step 4 solves it

    def update(self, t: int, policy: Tensor, mu: Tensor, problem: MatchingProblem) -> Tensor:
        # step 6: alpha = (mu - mu_bar)^T (mu_E - mu_bar) / ||mu - mu_bar||^2, in [0, 1]
        d = mu - self.mu_bar
        dd = float(d @ d)
        alpha = float(d @ (problem.mu_expert - self.mu_bar)) / dd if dd > 0 else 0.0
        alpha = min(max(alpha, 0.0), 1.0)  # on the segment: lambda stays a mixture
        self.mu_bar = self.mu_bar + alpha * d
        self.lam = torch.cat([(1 - alpha) * self.lam, self.lam.new_tensor([alpha])])
        self.policies.append(policy)
        self.mus.append(mu)
        gap = float((problem.mu_expert - self.mu_bar).norm())
        if self.best is None or gap < self.best[0] * (1 - 1e-12):  # ties keep the earlier
            self.best = (gap, self.w, self.lam)
        return self.mu_bar

    def outcome(self, problem: MatchingProblem) -> Outcome:
        assert self.best is not None
        _, w, lam = self.best
        return Outcome(w, lam, torch.stack(self.policies[: len(lam)]))
