"""SCIRL: Structured Classification for IRL (paper, Section IV-B, Algorithm 4; SPEC section 7).

The reward is linear, ``R_theta(s, a) = theta^T xi(s, a)``; the score function it induces under
the expert's policy is ``Q_theta(s, a) = theta^T mu_E(s, a)``, with ``mu_E`` the expert's feature
expectation of ``xi``. SCIRL finds theta by large-margin classification of the expert's actions
with the score ``Q_theta``, so the reward comes straight out of the classifier: no MDP is ever
solved. ``mu_E`` is estimated from D_E by LSTD-mu (default) or Monte-Carlo sums; for non-expert
actions, which the data never shows, the authors' heuristic ``mu(s, a) = gamma mu(s, a_E)``.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from lfd_torch.batch_rl import LinearFeatureExpectations, lstd_mu, monte_carlo_mu
from lfd_torch.features import StateActionFeatures, StateFeatures
from lfd_torch.losses import large_margin
from lfd_torch.mdp import TabularMDP
from lfd_torch.scores import ScoreFunction, greedy_policy_of_score
from lfd_torch.trainers.base import Batch, FitResult, Trainer

__all__ = ["SCIRLTrainer", "SCIRLScore"]


class _MonteCarloTable:
    """``mu(s, a)``: the mean Monte-Carlo sum over the visits of (s, a) in D_E; for the other
    actions of a visited state the heuristic ``gamma mu(s, a_E)``; 0 on unvisited states."""

    def __init__(self, d_e, sums: Tensor, n_states: int, n_actions: int, gamma: float) -> None:
        k = sums.shape[1]
        total = torch.zeros(n_states * n_actions, k, dtype=torch.float64)
        count = torch.zeros(n_states * n_actions, dtype=torch.float64)
        flat = d_e.states * n_actions + d_e.actions
        total.index_add_(0, flat, sums)
        count.index_add_(0, flat, torch.ones(len(flat), dtype=torch.float64))
        table = (total / count.clamp_min(1).unsqueeze(-1)).reshape(n_states, n_actions, k)
        seen = (count > 0).reshape(n_states, n_actions)
        expert_mu = (table * seen.unsqueeze(-1)).sum(1) / seen.sum(1).clamp_min(1).unsqueeze(-1)
        self.table = torch.where(seen.unsqueeze(-1), table, gamma * expert_mu.unsqueeze(1))

    def __call__(self, states: Tensor) -> Tensor:
        return self.table[states]


class SCIRLScore(ScoreFunction):
    """``Q_theta(s, a) = theta^T mu_E(s, a)``; ``theta`` is the trained parameter (from 0)."""

    def __init__(self, mu, dim: int, n_actions: int) -> None:
        super().__init__()
        self.mu, self.n_actions = mu, n_actions
        self.theta = nn.Parameter(torch.zeros(dim, dtype=torch.float64))

    def forward(self, states: Tensor) -> Tensor:
        if hasattr(self.mu, "dot"):  # LSTD-mu: theta^T Omega^T phi, without [N, A, k]
            return self.mu.dot(states, self.theta)
        return self.mu(states).to(torch.float64) @ self.theta


class SCIRLTrainer(Trainer):
    """SCIRL over the run's basis.

    Args:
        features: the state basis ``psi`` (tabular or RBF); ``phi = psi ⊗ e_a`` for LSTD-mu.
        mu: ``lstd`` (LSTD-mu on D_E, ridge ``lstd_ridge``) or ``mc`` (Monte-Carlo sums).
        reward_features: ``state`` (``xi = psi(s)``, SPEC default: R_E is state-only) or
            ``state-action`` (``xi = psi ⊗ e_a``).
        **kwargs: the :class:`~lfd_torch.trainers.base.Trainer` options (steps, optimizer, ...).
    """

    name = "scirl"

    def __init__(
        self,
        *,
        features: StateFeatures,
        mu: Literal["lstd", "mc"] = "lstd",
        reward_features: Literal["state", "state-action"] = "state",
        lstd_ridge: float = 0.1,
        **kwargs: object,
    ) -> None:
        super().__init__(**kwargs)  # type: ignore[arg-type]
        if self.batch_size is not None:
            raise ValueError(
                "SCIRL trains full batch (its classifier features are computed once for all of "
                "D_E); pass batch_size=None"
            )
        if mu not in ("lstd", "mc"):
            raise ValueError(f"mu must be 'lstd' or 'mc', got {mu!r}")
        if reward_features not in ("state", "state-action"):
            raise ValueError(
                f"reward_features must be 'state' or 'state-action', got {reward_features!r}"
            )
        self.features, self.mu_kind = features, mu
        self.reward_features, self.lstd_ridge = reward_features, lstd_ridge

    def _xi(self, phi: StateActionFeatures):  # (states, actions) -> [N, k]
        if self.reward_features == "state":
            return lambda s, a: self.features(s).to(torch.float64)
        return lambda s, a: phi(s, a).to(torch.float64)

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module:
        d_e = batch.expert
        phi = StateActionFeatures(self.features, batch.n_actions)
        xi = self._xi(phi)
        mu_fn: LinearFeatureExpectations | _MonteCarloTable
        if self.mu_kind == "lstd":
            mu_fn = lstd_mu(d_e, phi, xi, batch.gamma, ridge=self.lstd_ridge)
            mu_expert = mu_fn(d_e.states, d_e.actions)  # [N, k]
        else:
            if batch.n_states is None:
                raise ValueError("Monte-Carlo mu needs tabular (integer) states; use mu='lstd'")
            mu_expert = monte_carlo_mu(d_e, xi, batch.gamma)
            mu_fn = _MonteCarloTable(d_e, mu_expert, batch.n_states, batch.n_actions, batch.gamma)
        # heuristic for the actions the expert did not take: mu(s, a) = gamma mu(s, a_E)
        n, n_a = mu_expert.shape[0], batch.n_actions
        features = batch.gamma * mu_expert.unsqueeze(1).expand(n, n_a, -1).clone()
        features[torch.arange(n), d_e.actions] = mu_expert
        self.classifier_features = features  # [N, A, k]
        self.mu_expert = mu_expert  # [N, k]: mu_E(s_i, a_i) of each expert pair
        return SCIRLScore(mu_fn, mu_expert.shape[1], n_a)

    def data_loss(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        assert isinstance(score, SCIRLScore)  # the one build_score made
        q = self.classifier_features @ score.theta  # Q_theta(s_i, a) = theta^T mu(s_i, a)
        return large_margin(q, batch.expert.actions, self.margin)

    def finish(self, score: nn.Module | None, batch: Batch, mdp: TabularMDP | None) -> FitResult:
        assert isinstance(score, SCIRLScore) and batch.n_states is not None
        theta = score.theta.detach()
        all_states = torch.arange(batch.n_states, device=theta.device)
        phi = StateActionFeatures(self.features, batch.n_actions)
        xi_all = (
            self._xi(phi)(all_states, None)
            if self.reward_features == "state"
            else phi(all_states).to(torch.float64)
        )
        reward = xi_all @ theta
        if reward.dim() == 1:  # state-only reward, the same for every action
            reward = reward.unsqueeze(-1).expand(-1, batch.n_actions).clone()
        return FitResult(
            score=score,
            policy=greedy_policy_of_score(score, batch.n_states),
            reward=reward,
            policy_suffix="_policy",
        )
