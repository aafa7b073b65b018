"""Losses as pure functions (paper, Section IV-C; SPEC section 7).

All are differentiable through autograd; the max inside each is handled as a subgradient.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lfd_torch.setpolicy import greedy_policy

__all__ = [
    "margin_matrix",
    "large_margin",
    "sampled_bellman_residual",
    "expected_accuracy",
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
