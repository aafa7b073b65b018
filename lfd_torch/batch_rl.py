"""Batch RL from samples: LSTD-mu feature expectations, Monte-Carlo sums, LSTDQ / LSPI (SPEC 7).

Feature expectations ``mu^pi(s, a) = E[sum_t gamma^t xi(s_t, a_t) | s_0 = s, a_0 = a, pi]`` of
reward features ``xi`` are what SCIRL and the trajectory-matching algorithms compare; with the
model they are exact (:func:`exact_feature_expectations`), from data they come from LSTD-mu
(Klein et al. 2012) or Monte-Carlo sums. LSPI (Lagoudakis & Parr 2003) is the sample-based MDP
solver of the trajectory-matching family when the dynamics are unknown.

Features: ``phi`` is a :class:`~lfd_torch.features.StateActionFeatures` (``psi ⊗ e_a``), the
run's basis; ``xi`` is any callable ``(states, actions) -> [N, k]`` (state-only ``psi(s)`` by
default in SCIRL).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from lfd_torch.data import Transitions
from lfd_torch.features import StateActionFeatures
from lfd_torch.mdp import TabularMDP

nn_one_hot = torch.nn.functional.one_hot

__all__ = [
    "RewardFeatures",
    "LinearFeatureExpectations",
    "lstd_mu",
    "monte_carlo_mu",
    "exact_feature_expectations",
    "exact_feature_values",
    "LSPIResult",
    "lstdq",
    "lspi",
]

# (states, actions) -> [N, k]
RewardFeatures = Callable[[Tensor, Tensor], Tensor]


@dataclass
class LinearFeatureExpectations:
    """``mu(s, a) = Omega^T phi(s, a)``, the LSTD-mu estimate; callable on a batch."""

    omega: Tensor  # [p, k]
    phi: StateActionFeatures

    def __call__(self, states: Tensor, actions: Tensor | None = None) -> Tensor:
        """``[N, k]`` for given actions, ``[N, A, k]`` for every action."""
        if actions is None:
            return self.phi.contract(states, self.omega)
        return self.phi(states, actions).to(self.omega.dtype) @ self.omega


def _lstd_solve(f: Tensor, f_next: Tensor, gamma: float, y: Tensor, ridge: float) -> Tensor:
    """``(F^T (F - gamma F') + ridge I)^{-1} F^T Y``, solved on the active features only.

    A feature that is zero in every row of F and F' (a tabular state the data never visits) has
    a zero row and column in A and a zero row in ``F^T Y``, so its solution row is exactly 0:
    dropping it changes nothing and turns a 5,000-feature d=3 tabular system into one of the
    size of the data.
    """
    active = torch.nonzero((f != 0).any(0) | (f_next != 0).any(0)).squeeze(-1)
    fa, ga = f[:, active], f_next[:, active]
    a_mat = fa.T @ (fa - gamma * ga)
    eye = torch.eye(len(active), dtype=f.dtype, device=f.device)
    sol = torch.linalg.solve(a_mat + ridge * eye, fa.T @ y)
    out = torch.zeros((f.shape[1], *y.shape[1:]), dtype=f.dtype, device=f.device)
    out[active] = sol
    return out


def lstd_mu(
    data: Transitions,
    phi: StateActionFeatures,
    xi: RewardFeatures,
    gamma: float,
    *,
    policy: Callable[[Tensor], Tensor] | None = None,
    ridge: float = 0.1,
) -> LinearFeatureExpectations:
    """LSTD-mu: ``A = sum phi(s,a) (phi(s,a) - gamma phi(s',a'))^T``, ``B = sum phi(s,a) xi^T``,
    ``Omega = (A + ridge I)^{-1} B`` (SPEC section 7).

    On-policy (``policy=None``): ``a'`` is the action taken next in the same trajectory, and the
    last transition of each trajectory, which has none, is dropped. Off-policy: ``policy(states)
    -> [N, A]`` probabilities give ``phi(s', pi) = sum_a' pi(a'|s') phi(s', a')`` on every
    transition.
    """
    if policy is None:
        nxt = data.next_actions()
        keep = nxt.valid
        if not bool(keep.any()):
            raise ValueError(
                "on-policy LSTD-mu needs trajectories of at least two transitions "
                "(each pair (s, a), (s', a') comes from one trajectory)"
            )
        s, a, s2 = data.states[keep], data.actions[keep], data.next_states[keep]
        phi_next = phi(s2, nxt.actions[keep])
    else:
        s, a, s2 = data.states, data.actions, data.next_states
        probs = policy(s2).to(torch.float64)  # [N, A]
        phi_next = phi.expected(s2, probs)
    f = phi(s, a).to(torch.float64)
    omega = _lstd_solve(f, phi_next.to(torch.float64), gamma, xi(s, a).to(torch.float64), ridge)
    return LinearFeatureExpectations(omega, phi)


def monte_carlo_mu(data: Transitions, xi: RewardFeatures, gamma: float) -> Tensor:
    """Discounted sums ``sum_{k >= t} gamma^(k-t) xi(s_k, a_k)`` along each trajectory, one row
    per transition ``[N, k]`` (truncated at the end of the data, as the authors' MC estimate)."""
    feats = xi(data.states, data.actions).to(torch.float64)
    order = torch.argsort(data.trajectory_ids * (int(data.steps.max()) + 1) + data.steps)
    tid, step, f = data.trajectory_ids[order], data.steps[order], feats[order]
    n = len(f)
    # runs of consecutive steps of one trajectory; a gap in the steps starts a new run
    start = torch.ones(n, dtype=torch.bool, device=f.device)
    start[1:] = (tid[1:] != tid[:-1]) | (step[1:] != step[:-1] + 1)
    run_first = torch.cummax(torch.where(start, torch.arange(n, device=f.device), 0), 0).values
    rank = torch.arange(n, device=f.device) - run_first
    has_next = torch.zeros(n, dtype=torch.bool, device=f.device)
    has_next[:-1] = ~start[1:]
    out = f.clone()
    # G_t = f_t + gamma G_{t+1}: one vector step per position, from the end of the runs back
    for r in range(int(rank.max()), -1, -1):
        idx = torch.nonzero((rank == r) & has_next).squeeze(-1)
        out[idx] = f[idx] + gamma * out[idx + 1]
    result = torch.empty_like(out)
    result[order] = out
    return result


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
    if s <= 4096:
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


def exact_feature_expectations(
    mdp: TabularMDP, policy: Tensor, xi_table: Tensor, *, dense: Tensor | None = None
) -> Tensor:
    """Exact ``mu^pi(s, a) = xi(s, a) + gamma sum_s' P(s'|s, a) sum_a' pi(a'|s') mu^pi(s', a')``
    for an unbatched model: ``xi_table`` is ``[S, A, k]``, the result ``[S, A, k]``."""
    v = exact_feature_values(mdp, policy, xi_table, dense=dense)
    g = float(mdp.gamma)
    if dense is not None or mdp.n_states <= 4096:
        p = mdp.dense_transitions() if dense is None else dense
        return xi_table.to(torch.float64) + g * torch.einsum("sat,tk->sak", p, v)
    # mu(s, a) = xi(s, a) + gamma E_{s'}[V(s')] for every feature: expect() works on [k, S]
    return xi_table.to(torch.float64) + g * mdp.expect(v.T).permute(1, 2, 0)


@dataclass
class LSPIResult:
    """``w`` ``[p]``: ``Q(s, a) = w^T phi(s, a)``; ``iterations``; ``converged``."""

    w: Tensor
    phi: StateActionFeatures
    iterations: int
    converged: bool

    def q(self, states: Tensor) -> Tensor:
        """``[N, A]`` Q-values."""
        return self.phi.contract(states, self.w)

    def greedy_probs(self, states: Tensor) -> Tensor:
        """The policy uniform over the greedy set of Q at ``states``, ``[N, A]``."""
        from lfd_torch.setpolicy import greedy_policy

        return greedy_policy(self.q(states).unsqueeze(0)).squeeze(0)


def lstdq(
    data: Transitions,
    phi: StateActionFeatures,
    rewards: Tensor,
    gamma: float,
    next_probs: Tensor,
    *,
    ridge: float = 1e-2,
) -> Tensor:
    """LSTDQ: ``w = (A + ridge I)^{-1} b`` with ``A = sum phi(s,a)(phi(s,a) - gamma phi(s',
    pi))^T`` and ``b = sum phi(s,a) r`` (SPEC section 7); ``next_probs`` is pi at ``s'``."""
    f = phi(data.states, data.actions).to(torch.float64)
    phi_next = phi.expected(data.next_states, next_probs).to(torch.float64)
    return _lstd_solve(f, phi_next, gamma, rewards.to(torch.float64), ridge)


def lspi(
    data: Transitions,
    phi: StateActionFeatures,
    rewards: Tensor,
    gamma: float,
    *,
    ridge: float = 1e-2,
    tol: float = 1e-2,
    max_iter: int = 30,
) -> LSPIResult:
    """LSPI: LSTDQ evaluation + greedy improvement from ``w = 0`` until ``||w' - w|| < tol`` or
    ``max_iter`` iterations (SPEC section 7). ``rewards`` are the candidate reward at the
    samples, ``[N]``. The greedy policy is uniform over ties (at ``w = 0``: uniform).

    Everything that does not depend on the policy (the features of the samples, ``F^T F``,
    ``F^T r``) is computed once; an iteration costs one ``F^T Phi'_pi`` product, done block by
    block on the structure ``phi = psi ⊗ e_a`` (``N k (k A)`` flops instead of ``N (k A)^2``),
    and a solve on the features the data activates (see :func:`_lstd_solve`). Every iterate is
    the one :func:`lstdq` computes from the previous greedy policy (a test checks it).
    """
    if len(data) == 0:
        raise ValueError("LSPI needs transitions (D_R is empty)")
    n_a = phi.n_actions
    psi_s = phi.psi(data.states).to(torch.float64)
    psi_next = phi.psi(data.next_states).to(torch.float64)
    # states (psi columns) the data never touches give all-zero rows and columns: drop them
    cols = torch.nonzero((psi_s != 0).any(0) | (psi_next != 0).any(0)).squeeze(-1)
    psi_s, psi_next = psi_s[:, cols], psi_next[:, cols]
    k = len(cols)
    f = (psi_s.unsqueeze(-1) * nn_one_hot(data.actions, n_a).unsqueeze(-2)).flatten(-2)
    active = torch.nonzero((f != 0).any(0) | (psi_next != 0).any(0).repeat_interleave(n_a))
    active = active.squeeze(-1)
    fa = f[:, active]
    gram, b = fa.T @ fa, fa.T @ rewards.to(torch.float64)
    eye = torch.eye(len(active), dtype=torch.float64, device=f.device)
    by_action = [torch.nonzero(data.actions == a).squeeze(-1) for a in range(n_a)]
    w = torch.zeros(phi.dim, dtype=torch.float64, device=data.states.device)
    full_index = (cols.unsqueeze(-1) * n_a + torch.arange(n_a, device=cols.device)).flatten()
    result = LSPIResult(w, phi, 0, False)
    for it in range(1, max_iter + 1):
        probs = result.greedy_probs(data.next_states)  # [N, A]
        g = (psi_next.unsqueeze(-1) * probs.unsqueeze(-2)).flatten(-2)  # phi(s', pi)
        # F^T G block by block: row (j, a) only sees the samples that took action a, so the
        # product costs N k (k A) instead of N (k A)^2
        cross = torch.zeros(k, n_a, k * n_a, dtype=torch.float64, device=f.device)
        for a, idx in enumerate(by_action):
            if len(idx):
                cross[:, a] = psi_s[idx].T @ g[idx]
        cross = cross.reshape(k * n_a, k * n_a)[active][:, active]
        w_new = torch.zeros_like(w)
        w_new[full_index[active]] = torch.linalg.solve(gram - gamma * cross + ridge * eye, b)
        done = float((w_new - result.w).norm()) < tol
        result = LSPIResult(w_new, phi, it, done)
        if done:
            break
    return result
