"""The paper's criterion (Section V-B, SPEC section 6) and the per-Garnet statistics.

``T_A = E_rho |V_E - V_A| / E_rho |V_E|`` with ``V_E = V^{pi_E}_{R_E} = V*_{R_E}`` (the expert is
optimal for ``R_E``) and ``V_A = V^{pi_A}_{R_E}``, all exact, ``rho`` uniform over states.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from lfd_torch.mdp import EvalMethod, TabularMDP, fast_method, policy_evaluation, solve
from lfd_torch.setpolicy import greedy_policy

__all__ = [
    "expert_value",
    "normalized_error",
    "greedy_policy_of_reward",
    "normalized_error_of_reward",
    "per_garnet_stats",
]


def expert_value(mdp: TabularMDP) -> Tensor:
    """``V_E = V*_{R_E}`` of every MDP in the batch, ``[*batch, S]``."""
    return solve(mdp).q.amax(-1)


def normalized_error(
    mdp: TabularMDP,
    policy: Tensor,
    *,
    v_expert: Tensor | None = None,
    method: EvalMethod = "auto",
) -> Tensor:
    """``T`` of ``policy`` (``[*batch, S, A]`` probabilities) on ``mdp`` with its reward R_E.

    Pass ``v_expert`` (from :func:`expert_value`) to skip re-solving the MDP when many policies
    are scored on the same Garnet. Returns ``[*batch]``; an unbatched MDP also scores a stack of
    policies ``[K, S, A]`` at once. ``method`` is :func:`~lfd_torch.mdp.policy_evaluation`'s
    (``fast_method(mdp)``: the CSR evaluation above 256 states on CPU, whose ``V^pi`` agrees
    with ``auto``'s to the evaluation tolerance 1e-11).
    """
    rows = policy.sum(-1)
    if not torch.isfinite(policy).all() or (policy < 0).any() or (rows - 1).abs().max() > 1e-6:
        raise ValueError("policy must be [.., S, A] finite probabilities whose rows sum to 1")
    v_e = expert_value(mdp) if v_expert is None else v_expert
    v_a = policy_evaluation(mdp, policy.to(torch.float64), method=method)
    return (v_e - v_a).abs().mean(-1) / v_e.abs().mean(-1)


def greedy_policy_of_reward(mdp: TabularMDP, reward: Tensor) -> Tensor:
    """Uniform policy over the greedy set of ``Q*_reward`` (exact, with the true dynamics)."""
    if not torch.isfinite(reward).all():
        raise ValueError("reward contains NaN or inf; a learned reward must be finite")
    # only the greedy sets of Q* matter: the fastest exact evaluation (see fast_method)
    return greedy_policy(solve(mdp, reward.to(torch.float64), method=fast_method(mdp)).q)


def normalized_error_of_reward(
    mdp: TabularMDP,
    reward: Tensor,
    *,
    v_expert: Tensor | None = None,
    method: EvalMethod = "auto",
) -> Tensor:
    """``T`` of an IRL output: re-optimise ``reward`` exactly, then score its greedy policy.

    A trivial reward (all actions optimal) scores as the uniform random policy (SPEC section 6).
    """
    policy = greedy_policy_of_reward(mdp, reward)
    return normalized_error(mdp, policy, v_expert=v_expert, method=method)


def per_garnet_stats(t: np.ndarray | Tensor) -> tuple[float, float]:
    """From ``T[p, q]`` (Garnet p, data set q): the mean over all (p, q) and the paper's
    ``std_A``, the mean over Garnets of the standard deviation over data sets.

    The std over data sets is the population std (``ddof=0``), the paper's
    ``std_A^p = ((1/10) sum_q (T^{p,q} - T^p)^2)^(1/2)`` (Section V-B prints its factor 1/10; the
    subtraction of the mean is lost in the typesetting); a single data set per Garnet has no
    spread and gives ``std_A = 0``.
    """
    arr = np.asarray(t.detach().cpu() if isinstance(t, Tensor) else t, dtype=np.float64)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(
            f"expected T as a non-empty [n_garnets, n_datasets] array, got shape {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise ValueError("T contains NaN or inf")
    std = arr.std(axis=1)
    return float(arr.mean()), float(std.mean())
