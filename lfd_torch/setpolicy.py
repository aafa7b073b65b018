"""Set-policies (paper, Section III): greedy sets, H_pi and C_pi membership, safe and exact checks.

A set-policy is stored as a boolean mask ``[*batch, S, A]``: ``mask[s, a]`` is true when action
``a`` belongs to the set of state ``s`` (Definition 1; every row must be non-empty).
"""

from __future__ import annotations

import torch
from torch import Tensor

from lfd_torch.mdp import TabularMDP, greedy_set, greedy_tolerance, solve

__all__ = [
    "greedy_tolerance",
    "greedy_set",
    "greedy_policy",
    "support",
    "is_subset",
    "is_equal",
    "in_h",
    "optimal_set_policy",
    "in_c",
    "is_safe",
    "is_exact",
]


def greedy_policy(q: Tensor, tol: Tensor | float | None = None) -> Tensor:
    """The policy uniform over the greedy set of ``q`` (SPEC section 6), float64 ``[*, S, A]``."""
    mask = greedy_set(q, tol).to(torch.float64)
    return mask / mask.sum(-1, keepdim=True)


def support(policy: Tensor) -> Tensor:
    """Definition 3: the set-policy associated with ``policy``, ``Supp(pi(.|s))``."""
    return policy > 0


def is_subset(small: Tensor, big: Tensor) -> Tensor:
    """Definition 2: ``small(s) ⊂ big(s)`` for every state, per batch element ``[*batch]``."""
    return (~small | big).all(-1).all(-1)


def is_equal(first: Tensor, second: Tensor) -> Tensor:
    """Definition 2: equality of set-policies, per batch element."""
    return (first == second).all(-1).all(-1)


def in_h(q: Tensor, set_policy: Tensor) -> Tensor:
    """Eq. (8): ``Q ∈ H_pi`` iff ``argmax_a Q(s, a) = pi(s)`` for every state."""
    return is_equal(greedy_set(q), set_policy)


def optimal_set_policy(mdp: TabularMDP, reward: Tensor | None = None) -> Tensor:
    """Definition 4: ``pi*_R(s) = argmax_a Q*_R(s, a)``, the optimal actions of the reward."""
    return greedy_set(solve(mdp, reward).q)


def in_c(mdp: TabularMDP, reward: Tensor, set_policy: Tensor) -> Tensor:
    """``R ∈ C_pi`` iff ``pi*_R = pi`` (Section III): exactly the actions of ``pi`` are optimal."""
    return is_equal(optimal_set_policy(mdp, reward), set_policy)


def is_safe(learned: Tensor, expert: Tensor) -> Tensor:
    """Safe (Definitions 5 and 8): every action the learner picks is an expert action."""
    return is_subset(learned, expert)


def is_exact(learned: Tensor, expert: Tensor) -> Tensor:
    """Exact (Definitions 6 and 7): the learner's set-policy is the expert's."""
    return is_equal(learned, expert)
