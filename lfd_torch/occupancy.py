"""Exact, model-based feature expectations and occupancies (docs/spec.md section 7).

With the model, ``mu^pi(s, a) = xi(s, a) + gamma E_{s'}[sum_b pi(b|s') mu^pi(s', b)]`` is a linear
system: :func:`exact_feature_expectations` solves it for every feature at once,
:func:`exact_mean_feature_values` gives ``mu^pi(rho)`` for a uniform start through the adjoint
occupancy (one solve whatever the number of features), and :func:`occupancy` the discounted
state-action occupancy. What the trajectory-matching trainers compare with the model; the
sample-based estimates are in :mod:`lfd_torch.batch_rl`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from lfd_torch.mdp import (
    TabularMDP,
    chain_csr,
    csr_matches_index_add,
    csr_matvec,
    resolve_method,
)

__all__ = [
    "DENSE_KERNEL_MAX_STATES",
    "exact_feature_expectations",
    "exact_feature_values",
    "exact_mean_feature_values",
    "exact_mean_feature_values_each",
    "occupancy",
]

DENSE_KERNEL_MAX_STATES = 4096
"""The largest model whose exact feature expectations use the dense ``S x S`` kernel (one LU
factorisation for all features); above it they are iterative over the sparse table."""


def exact_feature_values(
    mdp: TabularMDP, policy: Tensor, xi_table: Tensor, *, dense: Tensor | None = None
) -> Tensor:
    """``V^pi_xi(s) = sum_a pi(a|s) mu^pi(s, a)`` for every feature, ``[S, k]``: the policy's
    value of each reward feature (an unbatched model).

    One LU factorisation of ``I - gamma P_pi`` serves all k features (dense up to 4096 states;
    pass ``dense = mdp.dense_transitions()`` to reuse it across calls); larger models use the
    sparse fixed-point iteration on every feature at once.
    """
    if mdp.batch_shape:
        raise ValueError("exact feature expectations take one MDP; loop over the batch")
    s = mdp.n_states
    xi_table = xi_table.to(torch.float64)
    pi = policy.to(torch.float64)
    xi_pi = torch.einsum("sa,sak->sk", pi, xi_table)  # [S, k]
    g = float(mdp.gamma)
    if s <= DENSE_KERNEL_MAX_STATES:
        p = mdp.dense_transitions() if dense is None else dense
        p_pi = torch.einsum("sa,sat->st", pi, p)
        eye = torch.eye(s, dtype=torch.float64, device=p_pi.device)
        return torch.linalg.solve(eye - g * p_pi, xi_pi)
    v = xi_pi.clone()
    bound = 1e-11 * (1 - g) / max(g, 1e-300)
    for _ in range(100_000):
        v_new = xi_pi + g * torch.einsum("sa,ksa->sk", pi, mdp.expect(v.T))
        step = (v_new - v).abs().max().item()
        v = v_new
        if step <= bound:
            break
    return v


def _adjoint_occupancy(
    mdp: TabularMDP, pi: Tensor, tol: float = 1e-13, *, fast: bool = True
) -> Tensor:
    """``y = (I - gamma P_pi)^{-T} rho`` (rho uniform): the discounted state occupancy, ``[S]``.

    The fixed point ``y <- rho + gamma P_pi^T y`` contracts by gamma in the L1 norm (``P_pi``
    is stochastic, y >= 0); it stops when the a-posteriori bound ``gamma / (1 - gamma)`` times
    the step is below ``tol`` times ``||y||_1 = 1 / (1 - gamma)``. On CPU (``fast``, where
    :func:`~lfd_torch.mdp.csr_matches_index_add`) the loop runs over a scipy CSR matrix and
    gives the torch loop's result bit for bit (:func:`_adjoint_occupancy_csr`).
    """
    from lfd_torch.mdp import _policy_table

    s, g = mdp.n_states, float(mdp.gamma)
    index, weight = _policy_table(mdp, pi)  # P_pi as [S, K] successors and weights
    # gamma / (1 - gamma) * step <= tol / (1 - gamma)
    bound = tol / max(g, 1e-300)
    if fast and index.device.type == "cpu" and csr_matches_index_add():
        return _adjoint_occupancy_csr(index, weight, g, bound)
    flat_index = index.reshape(-1)
    rho = torch.full((s,), 1.0 / s, dtype=torch.float64, device=weight.device)
    y = rho.clone()
    for _ in range(100_000):
        pushed = torch.zeros_like(y).index_add_(0, flat_index, (weight * y[:, None]).reshape(-1))
        y_new = rho + g * pushed
        step = float((y_new - y).abs().sum())
        y = y_new
        if step <= bound:
            return y
    raise RuntimeError("the adjoint fixed point did not converge (is gamma < 1?)")


def _adjoint_occupancy_csr(index: Tensor, weight: Tensor, g: float, bound: float) -> Tensor:
    """:func:`_adjoint_occupancy`'s loop with a scipy CSR ``P_pi^T`` on CPU: the same iterates
    bit for bit (the product sums in ``index_add_``'s order, :func:`chain_csr`; the other
    operations are single IEEE operations) at a fifth of the cost on a d=3 Garnet.

    The step is summed by numpy; where it is within a relative 1e-8 of the bound (the two sums
    of non-negative terms differ by far less), torch's sum decides, so the loop stops at the
    same sweep as the torch one.
    """
    s = index.shape[0]
    pt = csr_matvec(chain_csr(index, weight, transpose=True))
    rho = np.full(s, 1.0 / s)
    y = rho.copy()
    for _ in range(100_000):
        y_new = rho + g * pt(y)
        diff = np.abs(y_new - y)
        step = float(diff.sum())
        if abs(step - bound) <= 1e-8 * bound:
            step = float(torch.from_numpy(diff).sum())
        y = y_new
        if step <= bound:
            return torch.from_numpy(y)
    raise RuntimeError("the adjoint fixed point did not converge (is gamma < 1?)")


def _adjoint_occupancy_csr_each(index: Tensor, weight: Tensor, g: float, bound: float) -> Tensor:
    """:func:`_adjoint_occupancy_csr` of ``n`` chains ``[n, S, K]`` in lockstep, each with its
    own stopping rule: chain ``i``'s occupancy is that of ``_adjoint_occupancy_csr`` on chain
    ``i`` alone, bit for bit (a row of the block-diagonal ``P^T`` holds that chain's entries in
    their order; each chain's step is summed on its own slice). ``[n, S]``."""
    n, s, k = index.shape
    out = np.empty((n, s))
    rho1 = np.full(s, 1.0 / s)

    def program(members: list[int]) -> Any:
        sel = torch.tensor(members)
        offset = (torch.arange(len(members)) * s).reshape(-1, 1, 1)
        rows = (index[sel] + offset).reshape(-1, k)
        return csr_matvec(chain_csr(rows, weight[sel].reshape(-1, k), transpose=True))

    active = list(range(n))
    pt = program(active)
    rho = np.tile(rho1, n)
    y = rho.copy()
    for _ in range(100_000):
        y_new = rho + g * pt(y)
        diff = np.abs(y_new - y)
        finished = []
        for j in range(len(active)):
            part = diff[j * s : (j + 1) * s]
            step = float(part.sum())
            if abs(step - bound) <= 1e-8 * bound:
                step = float(torch.from_numpy(part).sum())
            if step <= bound:
                finished.append(j)
        y = y_new
        if finished:
            rows = y.reshape(len(active), s)
            for j in finished:
                out[active[j]] = rows[j]
            keep = [j for j in range(len(active)) if j not in finished]
            if not keep:
                return torch.from_numpy(out)
            active = [active[j] for j in keep]
            y = rows[keep].reshape(-1)
            rho = np.tile(rho1, len(active))
            pt = program(active)
    raise RuntimeError("the adjoint fixed point did not converge (is gamma < 1?)")


def exact_mean_feature_values_each(
    mdp: TabularMDP, policies: Tensor, xi_table: Tensor, *, dense: Tensor | None = None
) -> list[Tensor]:
    """``[exact_mean_feature_values(mdp, policies[i], xi_table, dense=dense) for i]``, bit for
    bit, with the occupancies of the ``n`` policies ``[n, S, A]`` computed in lockstep: one
    batched LU solve (the dense route), or the CPU sweeps of :func:`_adjoint_occupancy_csr`
    over a block-diagonal matrix, each policy with its own stopping rule. The other routes
    loop over the policies."""
    n = policies.shape[0]
    s = mdp.n_states
    iterative = resolve_method(mdp) == "richardson"
    cpu_sweeps = policies.device.type == "cpu" and csr_matches_index_add()
    lockstep = (iterative and cpu_sweeps) or (s <= DENSE_KERNEL_MAX_STATES and not iterative)
    if mdp.batch_shape or n == 1 or not lockstep:
        return [exact_mean_feature_values(mdp, pi, xi_table, dense=dense) for pi in policies]
    pis = policies.to(torch.float64)
    xi = xi_table.to(torch.float64)
    xi_pis = [torch.einsum("sa,sak->sk", pi, xi) for pi in pis]  # [S, k] each
    g = float(mdp.gamma)
    if iterative:
        from lfd_torch.mdp import _policy_table

        # each chain as _adjoint_occupancy builds it alone (a deterministic policy's has the
        # chosen action's successors only): the chains of one width run together
        tables = [_policy_table(mdp, pi) for pi in pis]
        occ: list[Tensor | None] = [None] * n
        for width in {t[0].shape[-1] for t in tables}:
            group = [i for i in range(n) if tables[i][0].shape[-1] == width]
            index = torch.stack([tables[i][0] for i in group])
            weight = torch.stack([tables[i][1] for i in group])
            ys = _adjoint_occupancy_csr_each(index, weight, g, 1e-13 / max(g, 1e-300))
            for j, i in enumerate(group):
                occ[i] = ys[j]
        return [yi @ xi_pis[i] for i, yi in enumerate(occ) if yi is not None]
    p = mdp.dense_transitions() if dense is None else dense
    p_pi = torch.stack([torch.einsum("sa,sat->st", pi, p) for pi in pis])
    eye = torch.eye(s, dtype=torch.float64, device=p_pi.device)
    rho = torch.full((s, 1), 1.0 / s, dtype=torch.float64, device=p_pi.device)
    y = torch.linalg.solve((eye - g * p_pi).transpose(-2, -1), rho)
    return [(y[i].T @ xi_pis[i]).squeeze(0) for i in range(n)]


def exact_mean_feature_values(
    mdp: TabularMDP, policy: Tensor, xi_table: Tensor, *, dense: Tensor | None = None
) -> Tensor:
    """``mu^pi(rho) = mean_s V^pi_xi(s)``, ``[k]`` (rho uniform), without the ``[S, k]`` table.

    ``mean_s V = (1/S) 1^T (I - gamma P_pi)^{-1} xi_pi = y^T xi_pi`` with the adjoint system
    ``(I - gamma P_pi)^T y = 1/S``: one right-hand side instead of k (the d=3 tabular basis has
    k = 1,000). Models above 4096 states average :func:`exact_feature_values`.
    """
    if mdp.batch_shape:
        raise ValueError("exact feature expectations take one MDP; loop over the batch")
    s = mdp.n_states
    iterative = resolve_method(mdp) == "richardson"
    if s > DENSE_KERNEL_MAX_STATES and not iterative:
        return exact_feature_values(mdp, policy, xi_table, dense=dense).mean(0)
    pi = policy.to(torch.float64)
    xi_pi = torch.einsum("sa,sak->sk", pi, xi_table.to(torch.float64))  # [S, k]
    if iterative:
        # above 256 states with gamma <= 0.95 (policy_evaluation's rule): the fixed point
        # y <- rho + gamma P_pi^T y over the sparse successor table, a scatter per sweep
        return _adjoint_occupancy(mdp, pi) @ xi_pi
    p = mdp.dense_transitions() if dense is None else dense
    p_pi = torch.einsum("sa,sat->st", pi, p)
    eye = torch.eye(s, dtype=torch.float64, device=p_pi.device)
    rho = torch.full((s, 1), 1.0 / s, dtype=torch.float64, device=p_pi.device)
    y = torch.linalg.solve((eye - float(mdp.gamma) * p_pi).T, rho)
    return (y.T @ xi_pi).squeeze(0)


def occupancy(mdp: TabularMDP, policy: Tensor, *, dense: Tensor | None = None) -> Tensor:
    """``y = (I - gamma P_pi)^{-T} rho`` (rho uniform), ``[S]``: ``mu^pi(rho) = sum_s y_s
    sum_a pi(a|s) xi(s, a)`` for any reward features. Dense LU up to 4096 states where the
    model is not iterated, else the sparse fixed point (:func:`_adjoint_occupancy`)."""
    if mdp.batch_shape:
        raise ValueError("exact feature expectations take one MDP; loop over the batch")
    s = mdp.n_states
    pi = policy.to(torch.float64)
    if s > DENSE_KERNEL_MAX_STATES or resolve_method(mdp) == "richardson":
        return _adjoint_occupancy(mdp, pi)
    p = mdp.dense_transitions() if dense is None else dense
    p_pi = torch.einsum("sa,sat->st", pi, p)
    eye = torch.eye(s, dtype=torch.float64, device=p_pi.device)
    rho = torch.full((s, 1), 1.0 / s, dtype=torch.float64, device=p_pi.device)
    return torch.linalg.solve((eye - float(mdp.gamma) * p_pi).T, rho).squeeze(-1)


def exact_feature_expectations(
    mdp: TabularMDP, policy: Tensor, xi_table: Tensor, *, dense: Tensor | None = None
) -> Tensor:
    """Exact ``mu^pi(s, a) = xi(s, a) + gamma sum_s' P(s'|s, a) sum_a' pi(a'|s') mu^pi(s', a')``
    for an unbatched model: ``xi_table`` is ``[S, A, k]``, the result ``[S, A, k]``."""
    v = exact_feature_values(mdp, policy, xi_table, dense=dense)
    g = float(mdp.gamma)
    if dense is not None or mdp.n_states <= DENSE_KERNEL_MAX_STATES:
        p = mdp.dense_transitions() if dense is None else dense
        return xi_table.to(torch.float64) + g * torch.einsum("sat,tk->sak", p, v)
    # mu(s, a) = xi(s, a) + gamma E_{s'}[V(s')] for every feature: expect() works on [k, S]
    return xi_table.to(torch.float64) + g * mdp.expect(v.T).permute(1, 2, 0)
