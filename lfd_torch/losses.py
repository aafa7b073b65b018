"""Losses as pure functions (paper, Section IV-C; SPEC section 7).

All are differentiable through autograd; the max inside each is handled as a subgradient.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

import torch
from torch import Tensor, nn

from lfd_torch.mdp import TabularMDP, j_star
from lfd_torch.setpolicy import greedy_policy

if TYPE_CHECKING:
    from lfd_torch.data import Batch
    from lfd_torch.scores import ScoreFunction

__all__ = [
    "margin_matrix",
    "large_margin",
    "sampled_bellman_residual",
    "expected_accuracy",
    "implied_reward",
]


def margin_matrix(actions: Tensor, n_actions: int, margin: float = 1.0) -> Tensor:
    """``l(s_i, a, a_i) = margin`` if ``a != a_i`` else 0, ``[N, A]``."""
    return margin * (1.0 - torch.nn.functional.one_hot(actions.long(), n_actions).to(torch.float64))


def large_margin(scores: Tensor, actions: Tensor, margin: float = 1.0) -> Tensor:
    """``(1/N) sum_i [max_a (Q(s_i, a) + l(s_i, a, a_i)) - Q(s_i, a_i)]`` (SPEC section 7)."""
    if scores.shape[0] == 0:
        raise ValueError("the large-margin loss needs at least one expert sample")
    l_mat = margin_matrix(actions, scores.shape[-1], margin).to(scores.dtype)
    chosen = scores.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    return ((scores + l_mat).amax(-1) - chosen).mean()


def sampled_bellman_residual(
    q_sa: Tensor,
    next_scores: Tensor,
    gamma: float | Tensor,
    terminated: Tensor | None = None,
) -> Tensor:
    """``r_j = Q(s_j, a_j) - gamma (1 - terminated_j) max_b Q(s'_j, b)`` per transition: the
    sampled ``J*Q``. A terminal successor has no value (SPEC section 10); a time-limit
    truncation is not terminal, so it is not passed here."""
    next_value = next_scores.amax(-1)
    if terminated is not None:
        # where, not a product: non-terminal rows stay bit-identical to the unmasked formula
        next_value = torch.where(terminated, torch.zeros_like(next_value), next_value)
    return q_sa - gamma * next_value


def expected_accuracy(scores: Tensor, actions: Tensor) -> float:
    """Mean probability that the greedy policy (uniform over the greedy set) picks the expert's
    action: 1 only when every expert action is the unique greedy action of its state."""
    pi = greedy_policy(scores.detach().to(torch.float64))
    return float(pi.gather(-1, actions.long().unsqueeze(-1)).mean())


def implied_reward(score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
    """``J*Q``: ``[S, A]`` exactly when ``mdp`` is given, else ``[N_R]`` sampled on D_R."""
    if mdp is not None:
        # a score function's table (nn.Module types its other attributes Tensor | Module)
        return j_star(mdp, cast("ScoreFunction", score).table(mdp.n_states))
    d_r = batch.transitions
    q_sa = score(d_r.states).gather(-1, d_r.actions.unsqueeze(-1)).squeeze(-1)
    return sampled_bellman_residual(q_sa, score(d_r.next_states), batch.gamma, d_r.terminated)
