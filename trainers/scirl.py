"""SCIRL: Structured Classification for IRL (paper, Section IV-B, Algorithm 4; SPEC section 7).

The reward is linear, ``R_theta(s, a) = theta^T xi(s, a)``; the score function it induces under
the expert's policy is ``Q_theta(s, a) = theta^T mu_E(s, a)``, with ``mu_E`` the expert's feature
expectation of ``xi``. SCIRL finds theta by large-margin classification of the expert's actions
with the score ``Q_theta``, so the reward comes straight out of the classifier: no MDP is ever
solved. ``mu_E`` is estimated from D_E by LSTD-mu (default) or Monte-Carlo sums; for non-expert
actions, which the data never shows, the authors' heuristic ``mu(s, a) = gamma mu(s, a_E)``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:  # annotations only (3.11's typing has them; 3.10 is supported)
    from typing_extensions import Unpack

import torch
from torch import Tensor, nn

from lfd_torch.batch_rl import (
    DENSE_LIMIT,
    KernelFeatureExpectations,
    LinearFeatureExpectations,
    lstd_mu,
    monte_carlo_mu,
)
from lfd_torch.features import StateActionFeatures, StateFeatures, tabled
from lfd_torch.losses import large_margin
from lfd_torch.mdp import TabularMDP
from lfd_torch.scores import ScoreFunction, greedy_policy_of_score
from lfd_torch.solvers import RewardFeatureTable
from lfd_torch.trainers.base import Batch, FitResult, GradientTrainer, LoopOptions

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


class _SparseMonteCarloTable:
    """:class:`_MonteCarloTable` on the visited states only (``[S_E, A, k]``, not ``[S, A, k]``:
    4 GB for a d = 4 tabular basis), the same numbers; 0 on the other states. Its :meth:`dot`
    gives ``theta^T mu(s, a)`` ``[N, A]`` without the ``[N, A, k]`` tensor."""

    def __init__(self, d_e, sums: Tensor, n_states: int, n_actions: int, gamma: float) -> None:
        visited, local = torch.unique(d_e.states, return_inverse=True)
        sub = type("_Local", (), {"states": local, "actions": d_e.actions})()
        self.inner = _MonteCarloTable(sub, sums, len(visited), n_actions, gamma)
        self.row = torch.full((n_states,), -1, dtype=torch.long, device=visited.device)
        self.row[visited] = torch.arange(len(visited), device=visited.device)
        self.n_actions = n_actions

    def _gather(self, values: Tensor, states: Tensor) -> Tensor:
        row = self.row[states]
        out = values[row.clamp_min(0)]
        return torch.where((row >= 0).view(-1, *([1] * (out.dim() - 1))), out, 0.0)

    def __call__(self, states: Tensor) -> Tensor:
        return self._gather(self.inner.table, states)

    def dot(self, states: Tensor, theta: Tensor) -> Tensor:
        return self._gather(self.inner.table.to(theta.dtype) @ theta, states)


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


class SCIRLTrainer(GradientTrainer):
    """SCIRL over the run's basis.

    Args:
        features: the state basis ``psi`` (tabular or RBF); ``phi = psi ⊗ e_a`` for LSTD-mu.
        expert_mu: ``lstd`` (LSTD-mu on D_E, ridge ``mu_ridge``) or ``monte-carlo`` (Monte-Carlo
            sums), as the trajectory-matching trainers.
        reward_features: ``state`` (``xi = psi(s)``, SPEC default: R_E is state-only) or
            ``state-action`` (``xi = psi ⊗ e_a``).
        implicit: never build the tables of the size of the basis (LSTD-mu in the sample space,
            the classifier's scores from ``mu_E(s_i, a_i)``, the reward by index); default:
            where they would have more than :data:`~lfd_torch.batch_rl.DENSE_LIMIT` entries (d =
            4 Garnets). The same fit up to rounding.
        **kwargs: the :class:`~lfd_torch.trainers.base.Trainer` options (steps, optimizer, ...).
    """

    name = "scirl"

    def __init__(
        self,
        *,
        features: StateFeatures,
        expert_mu: Literal["lstd", "monte-carlo"] = "lstd",
        reward_features: Literal["state", "state-action"] = "state",
        mu_ridge: float = 0.1,
        implicit: bool | None = None,
        **kwargs: Unpack[LoopOptions],
    ) -> None:
        super().__init__(**kwargs)
        if self.batch_size is not None:
            raise ValueError(
                "SCIRL trains full batch (its classifier features are computed once for all of "
                "D_E); pass batch_size=None"
            )
        if expert_mu not in ("lstd", "monte-carlo"):
            raise ValueError(f"expert_mu must be 'lstd' or 'monte-carlo', got {expert_mu!r}")
        if reward_features not in ("state", "state-action"):
            raise ValueError(
                f"reward_features must be 'state' or 'state-action', got {reward_features!r}"
            )
        self.features, self.expert_mu = features, expert_mu
        self.reward_features, self.mu_ridge = reward_features, mu_ridge
        self.implicit = implicit
        self.classifier_features: Tensor | None = None

    def _large(self, entries: int) -> bool:
        return entries > DENSE_LIMIT if self.implicit is None else self.implicit

    def _xi_dim(self, n_actions: int) -> int:
        return self.features.dim * (n_actions if self.reward_features == "state-action" else 1)

    def _xi(self, phi: StateActionFeatures):  # (states, actions) -> [N, k]
        if self.reward_features == "state":
            return lambda s, a: phi.psi(s).to(torch.float64)
        return lambda s, a: phi(s, a).to(torch.float64)

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module:
        d_e = batch.expert
        k, n_a = self._xi_dim(batch.n_actions), batch.n_actions
        self._psi = self.features
        if batch.n_states is not None and self._large(batch.n_states * n_a * k):
            self._psi = tabled(self.features)  # d = 4 RBF: psi at every state once
        phi = StateActionFeatures(self._psi, batch.n_actions)
        xi = self._xi(phi)
        mu_fn: (
            LinearFeatureExpectations
            | KernelFeatureExpectations
            | _MonteCarloTable
            | _SparseMonteCarloTable
        )
        if self.expert_mu == "lstd":
            mu_fn = lstd_mu(d_e, phi, xi, batch.gamma, ridge=self.mu_ridge, dual=self.implicit)
            mu_expert = mu_fn(d_e.states, d_e.actions)  # [N, k]
        else:
            if batch.n_states is None:
                raise ValueError(
                    "Monte-Carlo mu needs tabular (integer) states; use expert_mu='lstd'"
                )
            mu_expert = monte_carlo_mu(d_e, xi, batch.gamma)
            table = (
                _SparseMonteCarloTable
                if self._large(batch.n_states * n_a * k)
                else _MonteCarloTable
            )
            mu_fn = table(d_e, mu_expert, batch.n_states, n_a, batch.gamma)
        # heuristic for the actions the expert did not take: mu(s, a) = gamma mu(s, a_E)
        n = mu_expert.shape[0]
        self.classifier_features = None
        if not self._large(n * n_a * k):
            features = batch.gamma * mu_expert.unsqueeze(1).expand(n, n_a, -1).clone()
            features[torch.arange(n), d_e.actions] = mu_expert
            self.classifier_features = features  # [N, A, k]
        self.mu_expert = mu_expert  # [N, k]: mu_E(s_i, a_i) of each expert pair
        return SCIRLScore(mu_fn, mu_expert.shape[1], n_a)

    def data_loss(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        assert isinstance(score, SCIRLScore)  # the one build_score made
        if self.classifier_features is not None:
            q = self.classifier_features @ score.theta  # Q_theta(s_i, a) = theta^T mu(s_i, a)
        else:  # the same scores without [N, A, k]: theta^T mu_E(s_i, a_i), gamma times it
            e = (self.mu_expert @ score.theta).unsqueeze(-1)  # [N, 1]
            taken = nn.functional.one_hot(batch.expert.actions.long(), batch.n_actions).bool()
            q = torch.where(taken, e, batch.gamma * e)
        return large_margin(q, batch.expert.actions, self.margin)

    def finish(self, score: nn.Module | None, batch: Batch, mdp: TabularMDP | None) -> FitResult:
        assert isinstance(score, SCIRLScore) and batch.n_states is not None
        theta = score.theta.detach()
        n_s, n_a = batch.n_states, batch.n_actions
        if self._large(n_s * n_a * self._xi_dim(n_a)):  # theta^T xi without the [S, A, k] table
            psi = getattr(self, "_psi", self.features)
            xi_table = RewardFeatureTable(psi, n_s, n_a, self.reward_features)
            reward = xi_table.reward(theta)
        else:
            all_states = torch.arange(n_s, device=theta.device)
            phi = StateActionFeatures(self.features, n_a)
            xi_all = (
                self._xi(phi)(all_states, None)
                if self.reward_features == "state"
                else phi(all_states).to(torch.float64)
            )
            reward = xi_all @ theta
            if reward.dim() == 1:  # state-only reward, the same for every action
                reward = reward.unsqueeze(-1).expand(-1, n_a).clone()
        return FitResult(
            score=score,
            policy=greedy_policy_of_score(score, batch.n_states),
            reward=reward,
            policy_suffix="_policy",
        )
