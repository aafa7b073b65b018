"""Batch RL from samples: LSTD-mu feature expectations, Monte-Carlo sums, LSTDQ / LSPI (SPEC 7).

Feature expectations ``mu^pi(s, a) = E[sum_t gamma^t xi(s_t, a_t) | s_0 = s, a_0 = a, pi]`` of
reward features ``xi`` are what SCIRL and the trajectory-matching algorithms compare; with the
model they are exact (:mod:`lfd_torch.occupancy`), from data they come from LSTD-mu
(Klein et al. 2012) or Monte-Carlo sums. LSPI (Lagoudakis & Parr 2003) is the sample-based MDP
solver of the trajectory-matching family when the dynamics are unknown.

Features: ``phi`` is a :class:`~lfd_torch.features.StateActionFeatures` (``psi ⊗ e_a``), the
run's basis; ``xi`` is any callable ``(states, actions) -> [N, k]`` (state-only ``psi(s)`` by
default in SCIRL).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import torch
from torch import Tensor

from lfd_torch.data import Transitions, positions_in_runs
from lfd_torch.features import StateActionFeatures, TabularFeatures, state_index

# the model-based feature expectations live in lfd_torch.occupancy; re-exported here
from lfd_torch.occupancy import (  # noqa: E402
    DENSE_KERNEL_MAX_STATES,
    exact_feature_expectations,
    exact_feature_values,
    exact_mean_feature_values,
    occupancy,
)

nn_one_hot = torch.nn.functional.one_hot

__all__ = [
    "RewardFeatures",
    "LinearFeatureExpectations",
    "lstd_mu",
    "monte_carlo_mu",
    "exact_feature_expectations",
    "exact_feature_values",
    "exact_mean_feature_values",
    "SampleSystem",
    "LSPIResult",
    "lstdq",
    "lspi",
    "DENSE_LIMIT",
    "DENSE_KERNEL_MAX_STATES",
    "use_dual",
    "KernelSystem",
    "KernelFeatureExpectations",
    "mean_lstd_mu_dual",
    "occupancy",
]

# The largest ``phi.dim * psi.dim`` for which LSTD-mu and LSPI work in the feature space (the
# matrices of :class:`SampleSystem`, ``Omega`` ``[phi.dim, k]``): d <= 3 Garnets stay there, the
# same numbers as ever. Beyond it (d = 4: 50,000 x 10,000 tabular, 25,000 x 5,000 RBF) they work
# in the sample space, :class:`KernelSystem`: the same estimates up to rounding, in memory of the
# size of the data.
DENSE_LIMIT = 33_554_432


def use_dual(phi: StateActionFeatures, dual: bool | None = None) -> bool:
    """Whether LSTD works in the sample space (:class:`KernelSystem`): ``dual`` when given, else
    above :data:`DENSE_LIMIT`."""
    if dual is not None:
        return bool(dual)
    return phi.dim * phi.psi.dim > DENSE_LIMIT


def _rows(width: int, limit: int = 4_194_304) -> int:
    """Rows of a ``[rows, width]`` chunk of at most ``limit`` entries (32 MiB of float64)."""
    return max(1, limit // max(1, width))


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

    def dot(self, states: Tensor, theta: Tensor) -> Tensor:
        """``theta^T mu(s, a)`` for every action, ``[N, A]``, as ``phi(s, a)^T (Omega theta)``:
        one ``[p, k]`` product instead of the ``[N, A, k]`` tensor (differentiable in theta)."""
        return self.phi.contract(states, self.omega.to(theta.dtype) @ theta)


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


@dataclass
class _Woodbury:
    """Factors of :meth:`SampleSystem.woodbury`: ``chol`` of the blocks of D ``[A, k, k]``,
    ``y = D^{-1} M`` ``[A, k, U]``, ``z[a, u, v] = psi(u)^T y[a, :, v]`` ``[A, U, U]``."""

    chol: Tensor
    y: Tensor
    z: Tensor

    def lhs(self, probs: Tensor, gamma: float) -> Tensor:
        """``I - gamma G_pi Y``, ``[U, U]``, for ``pi(.|u)`` ``[U, A]``."""
        k_mat = torch.einsum("ua,auv->uv", probs, self.z)
        return torch.eye(len(k_mat), dtype=k_mat.dtype, device=k_mat.device) - gamma * k_mat


class SampleSystem:
    """The policy-independent parts of LSTD on one data set, for ``phi = psi ⊗ e_a``.

    LSTDQ and off-policy LSTD-mu both solve ``(F^T F - gamma F^T G_pi + ridge I) x = F^T Y``
    with ``F = phi(s, a)`` and ``G_pi = psi(s') ⊗ pi(.|s')``. Built once per data set (an
    :class:`~lfd_torch.solvers.LSPISolver` keeps one for its 10 solves and their LSTD-mu
    estimates), it holds:

    - the features the samples touch: the others have all-zero rows and an exactly-zero
      solution;
    - ``F^T F`` block by block (row ``(j, a)`` only sees the samples that took ``a``);
    - ``H[a, u, j] = sum_{n: a_n = a, s'_n = u} psi_j(s_n)`` over the distinct next states ``u``,
      so that ``F^T G_pi = sum_u H[., u, .] (psi(u) ⊗ pi(.|u))`` costs ``A U k (k A)`` flops for
      a policy given state by state, against ``N (k A)^2`` for the dense product (when the data
      repeats next states, ``A U < N``; otherwise the per-action product, ``N k (k A)``, is used).

    Same matrices as the dense formula, summed in another order (a test compares them).
    """

    def __init__(
        self,
        phi: StateActionFeatures,
        states: Tensor,
        actions: Tensor,
        next_states: Tensor,
        terminated: Tensor | None = None,
    ) -> None:
        if len(states) == 0:
            raise ValueError("LSTD needs transitions (the data set is empty)")
        self.phi, self.n_a = phi, phi.n_actions
        dev = states.device
        psi_s = phi.psi(states).to(torch.float64)
        states_next = next_states
        uniq, inv = torch.unique(states_next, dim=0, return_inverse=True)
        psi_u = phi.psi(uniq).to(torch.float64)
        touched = (psi_s != 0).any(0) | (psi_u != 0).any(0)
        self.cols = torch.nonzero(touched).squeeze(-1)
        self.k = k = len(self.cols)
        self.psi_s, self.psi_u = psi_s[:, self.cols], psi_u[:, self.cols]
        self.next_states_unique = uniq
        self.inv = inv
        n_a = self.n_a
        # feature (j, a) of the restricted basis is j * A + a. Active: nonzero at some sample.
        # A feature that no sample touches has a zero row in F^T (F - gamma G) and in F^T Y,
        # so its solution is exactly 0 and its column only ever multiplies that 0: drop both
        at_sample = torch.zeros(k, n_a, dtype=torch.bool, device=dev)
        nz = torch.nonzero(self.psi_s != 0)
        at_sample[nz[:, 1], actions[nz[:, 0]]] = True
        self.active = torch.nonzero(at_sample.flatten()).squeeze(-1)
        self.by_action = [torch.nonzero(actions == a).squeeze(-1) for a in range(n_a)]
        # F^T F is block diagonal: block a = sum over the samples that took a of psi psi^T
        self.gram_blocks = torch.stack(
            [self.psi_s[idx].T @ self.psi_s[idx] for idx in self.by_action]
        )  # [A, k, k]
        n_u = len(uniq)
        self.aggregated = n_a * n_u < len(states)
        # A terminal transition's successor has no value (SPEC section 10): its row of G_pi is
        # zero, so it adds to F^T F and F^T Y but never to the next-state aggregates
        self.live = None if terminated is None or not bool(terminated.any()) else ~terminated
        h = torch.zeros(n_a * n_u, k, dtype=torch.float64, device=dev)
        if self.live is None:
            h.index_add_(0, actions * n_u + inv, self.psi_s)
        else:
            live = self.live
            h.index_add_(0, (actions * n_u + inv)[live], self.psi_s[live])
        self.h = h.reshape(n_a, n_u, k)
        self._woodbury: dict[float, _Woodbury] = {}
        # index of restricted feature (j, a) in the full basis
        full = self.cols.unsqueeze(-1) * n_a + torch.arange(n_a, device=dev)
        self.full_index = full.flatten()[self.active]
        self.n_samples = len(states)

    @cached_property
    def gram(self) -> Tensor:
        """``F^T F`` on the active features (the direct route only: built on first use)."""
        k, n_a = self.k, self.n_a
        gram = torch.zeros(k, n_a, k, n_a, dtype=torch.float64, device=self.h.device)
        for a in range(n_a):
            gram[:, a, :, a] = self.gram_blocks[a]
        return gram.reshape(k * n_a, k * n_a)[self.active][:, self.active]

    @cached_property
    def eye(self) -> Tensor:
        return torch.eye(len(self.active), dtype=torch.float64, device=self.h.device)

    def check(self, data: Transitions) -> SampleSystem:
        """``self`` if it was built on ``data`` (same number of transitions), else an error."""
        if self.n_samples != len(data):
            raise ValueError(
                f"this SampleSystem was built on {self.n_samples} transitions, the data has "
                f"{len(data)}: build it with SampleSystem.of(data, phi)"
            )
        return self

    @classmethod
    def of(cls, data: Transitions, phi: StateActionFeatures) -> SampleSystem:
        """The system of every transition of ``data``."""
        return cls(phi, data.states, data.actions, data.next_states, data.terminated)

    def ft(self, y: Tensor) -> Tensor:
        """``F^T Y`` on the active features, ``[n_active, *Y.shape[1:]]``."""
        blocks = self.ft_blocks(y)  # [A, k, ...]; feature (j, a) is row j * A + a
        return blocks.transpose(0, 1).reshape(self.k * self.n_a, *y.shape[1:])[self.active]

    def cross(self, probs: Tensor, *, per_sample: bool = False) -> Tensor:
        """``F^T G_pi`` on the active features: ``probs`` is ``pi(.|u)`` at the distinct next
        states ``[U, A]``, or with ``per_sample`` the next-action probabilities of each
        transition ``[N, A]`` (on-policy LSTD: the action taken next)."""
        k, n_a = self.k, self.n_a
        p = probs.to(torch.float64)
        if self.aggregated and not per_sample:
            g_u = (self.psi_u.unsqueeze(-1) * p.unsqueeze(-2)).flatten(-2)  # [U, k A]
            cross = torch.einsum("auj,um->jam", self.h, g_u)
        else:
            psi_next = self.psi_u[self.inv]
            if self.live is not None:
                psi_next = psi_next * self.live.unsqueeze(-1).to(psi_next.dtype)
            if not per_sample:
                p = p[self.inv]
            g = (psi_next.unsqueeze(-1) * p.unsqueeze(-2)).flatten(-2)  # [N, k A]
            cross = torch.zeros(k, n_a, k * n_a, dtype=torch.float64, device=g.device)
            for a, idx in enumerate(self.by_action):
                if len(idx):
                    cross[:, a] = self.psi_s[idx].T @ g[idx]
        return cross.reshape(k * n_a, k * n_a)[self.active][:, self.active]

    @property
    def low_rank(self) -> bool:
        """Whether the state-wise solves go through Woodbury (fewer distinct next states than
        features: ``U < k A``)."""
        return len(self.next_states_unique) < self.k * self.n_a

    def woodbury(self, ridge: float) -> _Woodbury:
        """The policy-independent factors of ``(D - gamma M G_pi)^{-1}`` for one ridge.

        ``F^T F + ridge I = D`` is block diagonal (one ``k x k`` block per action) and
        ``F^T G_pi = M G_pi`` with ``M[(j, a), u] = H[a, u, j]`` and ``G_pi[u, (j, a')] =
        psi_j(u) pi(a'|u)``: a rank-``U`` product. By the Woodbury identity

            (D - gamma M G)^{-1} = D^{-1} + gamma Y (I - gamma G Y)^{-1} G D^{-1},  Y = D^{-1} M,

        and ``G Y = sum_a' pi(a'|u) Z[a', u, v]`` with ``Z[a, u, v] = psi(u)^T Y[a, :, v]``. Y and
        Z are computed once per data set and ridge; a policy then costs an ``A U^2`` sum and one
        ``U x U`` solve instead of a ``(k A)^2`` product and a ``k A`` solve.
        """
        if ridge not in self._woodbury:
            eye = torch.eye(self.k, dtype=torch.float64, device=self.h.device)
            chol = torch.linalg.cholesky(self.gram_blocks + ridge * eye)  # [A, k, k]
            y = torch.cholesky_solve(self.h.transpose(1, 2), chol)  # [A, k, U] = D^{-1} M
            z = torch.einsum("uj,ajv->auv", self.psi_u, y)  # [A, U, U]
            self._woodbury[ridge] = _Woodbury(chol, y, z)
        return self._woodbury[ridge]

    def ft_blocks(self, y: Tensor) -> Tensor:
        """``F^T Y`` by action block, ``[A, k, *Y.shape[1:]]`` (every restricted feature)."""
        y = y.to(torch.float64)
        return torch.stack(
            [torch.tensordot(self.psi_s[idx], y[idx], dims=([0], [0])) for idx in self.by_action]
        )

    def to_full(self, blocks: Tensor) -> Tensor:
        """``[A, k, ...]`` blocks to the full basis ``[psi.dim * A, ...]`` (index ``j A + a``)."""
        out = torch.zeros(
            self.phi.psi.dim, self.n_a, *blocks.shape[2:], dtype=blocks.dtype, device=blocks.device
        )
        out[self.cols] = blocks.transpose(0, 1)
        return out.reshape(self.phi.dim, *blocks.shape[2:])

    def solve_low_rank(self, probs: Tensor, y: Tensor, gamma: float, ridge: float) -> Tensor:
        """:meth:`solve` through :meth:`woodbury`, for ``pi(.|u)`` at the distinct next states;
        ``y`` are the per-sample targets ``[N, m]``; the result is in the full basis."""
        wb = self.woodbury(ridge)
        c = torch.cholesky_solve(self.ft_blocks(y), wb.chol)  # [A, k, m] = D^{-1} F^T Y
        p = probs.to(torch.float64)
        qc = torch.einsum("uj,ajm->uam", self.psi_u, c)
        x = torch.linalg.solve(wb.lhs(p, gamma), torch.einsum("ua,uam->um", p, qc))
        return self.to_full(c + gamma * torch.einsum("ajv,vm->ajm", wb.y, x))

    def solve(
        self, probs: Tensor, rhs: Tensor, gamma: float, ridge: float, *, per_sample: bool = False
    ) -> Tensor:
        """``(F^T F - gamma F^T G_pi + ridge I)^{-1} rhs`` in the full basis (zeros elsewhere);
        ``rhs`` is on the active features (from :meth:`ft`), ``probs`` as in :meth:`cross`."""
        a_mat = self.gram - gamma * self.cross(probs, per_sample=per_sample) + ridge * self.eye
        sol = torch.linalg.solve(a_mat, rhs)
        out = torch.zeros(self.phi.dim, *rhs.shape[1:], dtype=torch.float64, device=rhs.device)
        out[self.full_index] = sol
        return out


def lstd_mu(
    data: Transitions,
    phi: StateActionFeatures,
    xi: RewardFeatures,
    gamma: float,
    *,
    policy: Callable[[Tensor], Tensor] | None = None,
    ridge: float = 0.1,
    system: SampleSystem | KernelSystem | None = None,
    dual: bool | None = None,
) -> LinearFeatureExpectations | KernelFeatureExpectations:
    """LSTD-mu: ``A = sum phi(s,a) (phi(s,a) - gamma phi(s',a'))^T``, ``B = sum phi(s,a) xi^T``,
    ``Omega = (A + ridge I)^{-1} B`` (SPEC section 7).

    On-policy (``policy=None``): ``a'`` is the action taken next in the same trajectory, and the
    last transition of each trajectory, which has none, is dropped. Off-policy: ``policy(states)
    -> [N, A]`` probabilities give ``phi(s', pi) = sum_a' pi(a'|s') phi(s', a')`` on every
    transition; ``policy`` must be a function of the state alone (it is evaluated once per
    distinct next state). ``system`` reuses a :class:`SampleSystem` built on ``data``
    (off-policy only: the on-policy system is built on the pairs of consecutive steps).

    ``dual`` (default: :func:`use_dual`, above :data:`DENSE_LIMIT`) solves in the sample space
    (:class:`KernelSystem`) and returns a :class:`KernelFeatureExpectations`: the same estimate
    up to rounding, without the ``[phi.dim, k]`` matrix Omega (4 GB for a d = 4 tabular basis).
    """
    if ridge <= 0:
        raise ValueError(f"LSTD-mu needs ridge > 0, got {ridge}")
    if isinstance(system, KernelSystem) or (system is None and use_dual(phi, dual)):
        kernel_system = system if isinstance(system, KernelSystem) else None
        return _lstd_mu_dual(data, phi, xi, gamma, policy, ridge, kernel_system)
    assert system is None or isinstance(system, SampleSystem)
    if policy is not None:
        system = SampleSystem.of(data, phi) if system is None else system.check(data)
        probs = policy(system.next_states_unique).to(torch.float64)  # [U, A]
        y = xi(data.states, data.actions).to(torch.float64)
        if system.low_rank:
            return LinearFeatureExpectations(system.solve_low_rank(probs, y, gamma, ridge), phi)
        return LinearFeatureExpectations(system.solve(probs, system.ft(y), gamma, ridge), phi)
    nxt = data.next_actions()
    # a terminal transition has no a' and needs none: its successor term is zero
    keep = nxt.valid | data.terminated
    if not bool(keep.any()):
        raise ValueError(
            "on-policy LSTD-mu needs trajectories of at least two transitions "
            "(each pair (s, a), (s', a') comes from one trajectory)"
        )
    s, a, s2 = data.states[keep], data.actions[keep], data.next_states[keep]
    system = SampleSystem(phi, s, a, s2, data.terminated[keep])
    probs = nn_one_hot(nxt.actions[keep], phi.n_actions)
    y = system.ft(xi(s, a))
    omega = system.solve(probs, y, gamma, ridge, per_sample=True)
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
    rank = positions_in_runs(start)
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
    phi_next = torch.where(data.terminated.unsqueeze(-1), 0.0, phi_next)  # terminal: no value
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
    system: SampleSystem | KernelSystem | None = None,
    dual: bool | None = None,
) -> LSPIResult:
    """LSPI: LSTDQ evaluation + greedy improvement from ``w = 0`` until ``||w' - w|| < tol`` or
    ``max_iter`` iterations (SPEC section 7). ``rewards`` are the candidate reward at the
    samples, ``[N]``. The greedy policy is uniform over ties (at ``w = 0``: uniform).

    Everything that does not depend on the policy (``F^T F``, ``F^T r``, the next-state
    aggregates of :class:`SampleSystem`; pass ``system`` to reuse one across calls on the same
    data) is computed once; an iteration costs the greedy policy at the distinct next states,
    one ``F^T G_pi`` product and a solve on the features the data activates. Every iterate is
    the one :func:`lstdq` computes from the previous greedy policy (a test checks it).

    ``dual`` (default: :func:`use_dual`), or a :class:`KernelSystem` as ``system``: the same
    iterates up to rounding, solved in the sample space (``N x N`` systems, for wide bases).
    """
    if len(data) == 0:
        raise ValueError("LSPI needs transitions (D_R is empty)")
    from lfd_torch.setpolicy import greedy_policy

    if ridge <= 0:
        raise ValueError(f"LSPI needs ridge > 0 (SPEC: 1e-3 to 0.1), got {ridge}")
    if isinstance(system, KernelSystem) or (system is None and use_dual(phi, dual)):
        kernel_system = KernelSystem.of(data, phi) if system is None else system.check(data)
        assert isinstance(kernel_system, KernelSystem)
        return _lspi_dual(kernel_system, phi, rewards, gamma, ridge, tol, max_iter)
    system = SampleSystem.of(data, phi) if system is None else system.check(data)
    assert isinstance(system, SampleSystem)
    psi_u = system.psi_u  # [U, k] on the restricted columns: Q(u, .) = psi(u)^T W
    n_a = phi.n_actions
    w = torch.zeros(phi.dim, dtype=torch.float64, device=psi_u.device)
    result = LSPIResult(w, phi, 0, False)
    q_u = torch.zeros(len(psi_u), n_a, dtype=torch.float64, device=psi_u.device)
    if system.low_rank:
        # Woodbury (SampleSystem.woodbury): w = c + gamma Y x, x solves (I - gamma G_pi Y) x =
        # G_pi c; everything but the U x U system is computed once per call
        wb = system.woodbury(ridge)
        c = torch.cholesky_solve(system.ft_blocks(rewards.unsqueeze(-1)), wb.chol)[..., 0]
        qc = psi_u @ c.T  # [U, A]: Q of c at the distinct next states

        def evaluate(probs: Tensor) -> tuple[Tensor, Tensor]:  # (w, Q at the next states)
            x = torch.linalg.solve(wb.lhs(probs, gamma), (probs * qc).sum(-1))
            w_new = system.to_full(c + gamma * torch.einsum("ajv,v->aj", wb.y, x))
            return w_new, qc + gamma * torch.einsum("auv,v->ua", wb.z, x)
    else:
        b = system.ft(rewards)

        def evaluate(probs: Tensor) -> tuple[Tensor, Tensor]:
            w_new = system.solve(probs, b, gamma, ridge)
            return w_new, psi_u @ w_new.reshape(phi.psi.dim, n_a)[system.cols]

    for it in range(1, max_iter + 1):
        probs = greedy_policy(q_u.unsqueeze(0)).squeeze(0)  # [U, A]
        w_new, q_u = evaluate(probs)
        done = float((w_new - result.w).norm()) < tol
        result = LSPIResult(w_new, phi, it, done)
        if done:
            break
    return result


class KernelSystem:
    """LSTD for ``phi = psi ⊗ e_a`` in the sample space, for bases too wide for
    :class:`SampleSystem` (d = 4: ``phi.dim`` 50,000 tabular, 25,000 RBF).

    LSTDQ and LSTD-mu solve ``(F^T (F - gamma G) + ridge I) x = F^T Y``; the solution lies in
    the row space of F, ``x = F^T alpha``, with ``(F F^T - gamma G F^T + ridge I) alpha = Y``: an
    ``N x N`` system whose matrices are kernels of the samples,
    ``(F F^T)[n, m] = [a_n = a_m] psi(s_n)^T psi(s_m)`` and
    ``(G F^T)[n, m] = live_n pi(a_m|s'_n) psi(s'_n)^T psi(s_m)``. Nothing of the size of the
    basis is built but ``psi`` at the distinct states of the data (for a tabular basis not even
    that: their kernel is the identity). The estimates are the feature-space ones up to rounding
    (a test compares them).
    """

    def __init__(
        self,
        phi: StateActionFeatures,
        states: Tensor,
        actions: Tensor,
        next_states: Tensor,
        terminated: Tensor | None = None,
    ) -> None:
        if len(states) == 0:
            raise ValueError("LSTD needs transitions (the data set is empty)")
        self.phi, self.n_a = phi, phi.n_actions
        self.n_samples = n = len(states)
        self.actions = actions.long()
        uniq, inv = torch.unique(next_states, dim=0, return_inverse=True)
        self.next_states_unique, self.inv = uniq, inv
        z, z_inv = torch.unique(torch.cat([states, uniq]), dim=0, return_inverse=True)
        self.z_states = z  # the distinct states of the data (s and s')
        self.at_sample, self.at_next = z_inv[:n], z_inv[n:]  # [N] and [U] indices into z
        self.tabular = isinstance(phi.psi, TabularFeatures) and not states.dtype.is_floating_point
        dev = states.device
        self.n_states_psi = int(phi.psi.n_states or 0)
        if self.tabular:
            self.z_index = state_index(z, self.n_states_psi)
            kz = torch.eye(len(z), dtype=torch.float64, device=dev)  # one-hot: orthonormal
            self.psi_z = None
        else:
            step = _rows(phi.psi.dim)
            self.psi_z = torch.cat(
                [phi.psi(z[i : i + step]).to(torch.float64) for i in range(0, len(z), step)]
            )  # [Z, k]
            kz = self.psi_z @ self.psi_z.T
        self.kz = kz
        self.onehot = nn_one_hot(self.actions, self.n_a).to(torch.float64)  # [N, A]
        k_ss = kz[self.at_sample][:, self.at_sample]
        self.fft = k_ss * (self.actions.unsqueeze(1) == self.actions.unsqueeze(0))
        live = None if terminated is None or not bool(terminated.any()) else ~terminated
        self.live = live
        k_next = kz[self.at_next[inv]][:, self.at_sample]  # [N, N]: psi(s'_n)^T psi(s_m)
        if live is not None:
            k_next = k_next * live.unsqueeze(1).to(k_next.dtype)
        self.k_next = k_next
        self.eye = torch.eye(n, dtype=torch.float64, device=dev)

    @classmethod
    def of(cls, data: Transitions, phi: StateActionFeatures) -> KernelSystem:
        """The system of every transition of ``data``."""
        return cls(phi, data.states, data.actions, data.next_states, data.terminated)

    def check(self, data: Transitions) -> KernelSystem:
        """``self`` if it was built on ``data`` (same number of transitions), else an error."""
        if self.n_samples != len(data):
            raise ValueError(
                f"this KernelSystem was built on {self.n_samples} transitions, the data has "
                f"{len(data)}: build it with KernelSystem.of(data, phi)"
            )
        return self

    def matrix(self, next_probs: Tensor, gamma: float, ridge: float) -> Tensor:
        """``F F^T - gamma G F^T + ridge I`` for the next-action probabilities of each
        transition ``[N, A]`` (``pi(.|s'_n)``, or the action taken next on-policy)."""
        p = next_probs.to(torch.float64)[:, self.actions]  # [n, m] = pi(a_m | s'_n)
        return self.fft - gamma * (self.k_next * p) + ridge * self.eye

    def kernel(self, states: Tensor) -> Tensor:
        """``psi(s)^T psi(s_m)`` for query states and every sample, ``[n, N]``."""
        if self.tabular:
            idx = state_index(states, self.n_states_psi)
            at = self.z_index[self.at_sample]
            return (idx.unsqueeze(1) == at.unsqueeze(0)).to(torch.float64)
        assert self.psi_z is not None
        return self.phi.psi(states).to(torch.float64) @ self.psi_z[self.at_sample].T

    def primal(self, alpha: Tensor) -> Tensor:
        """``F^T alpha`` in the full basis ``[phi.dim, *alpha.shape[1:]]`` (index ``j A + a``)."""
        a = alpha.to(torch.float64)
        rest = a.shape[1:]
        if self.tabular:
            out = torch.zeros(self.phi.dim, *rest, dtype=torch.float64, device=a.device)
            rows = self.z_index[self.at_sample] * self.n_a + self.actions
            return out.index_add_(0, rows, a)
        assert self.psi_z is not None
        flat = a.reshape(self.n_samples, -1)  # [N, m]
        per = flat.unsqueeze(1) * self.onehot.unsqueeze(-1)  # [N, A, m]
        out = torch.einsum("nk,nam->kam", self.psi_z[self.at_sample], per)
        return out.reshape(self.phi.dim, *rest)

    def mean_weights(self, policy: Tensor) -> Tensor:
        """``v_m = phi(s_m, a_m)^T w`` with ``w = mean_s psi(s) ⊗ pi(.|s)`` over every state
        (rho uniform) for a policy ``[S, A]``: ``mu^pi(rho) = v^T alpha`` for ``x = F^T alpha``."""
        pi = policy.to(torch.float64)
        n_states = pi.shape[0]
        if self.tabular:
            return pi[self.z_index[self.at_sample], self.actions] / n_states
        assert self.psi_z is not None
        psi, step = self.phi.psi, _rows(self.phi.psi.dim)
        all_states = torch.arange(n_states, device=pi.device)
        w = torch.zeros(psi.dim, self.n_a, dtype=torch.float64, device=pi.device)
        for i in range(0, n_states, step):
            w += psi(all_states[i : i + step]).to(torch.float64).T @ pi[i : i + step]
        w = w / n_states
        return (self.psi_z[self.at_sample] * w[:, self.actions].T).sum(-1)


def _xi_dot(xi: RewardFeatures, states: Tensor, actions: Tensor, z: Tensor) -> Tensor:
    """``sum_n z_n xi(s_n, a_n)``, ``[k]``, a chunk of samples at a time."""
    out: Tensor | None = None
    step = 256
    for i in range(0, len(states), step):
        f = xi(states[i : i + step], actions[i : i + step]).to(torch.float64)
        part = z[i : i + step].to(torch.float64) @ f
        out = part if out is None else out + part
    assert out is not None
    return out


@dataclass
class KernelFeatureExpectations:
    """``mu(s, a) = phi(s, a)^T F^T C``: LSTD-mu in the sample space (:class:`KernelSystem`),
    ``C = (F F^T - gamma G F^T + ridge I)^{-1} Y`` ``[N, k]``; the interface of
    :class:`LinearFeatureExpectations` (``omega = F^T C`` is built only when asked for)."""

    system: KernelSystem
    coef: Tensor  # [N, k]
    phi: StateActionFeatures

    @property
    def omega(self) -> Tensor:
        return self.system.primal(self.coef)

    def _chunks(self, states: Tensor):
        # a chunk's psi(s) [n, k] and kernel [n, N] both bounded
        step = _rows(self.system.n_samples + self.phi.psi.dim)
        for i in range(0, len(states), step):
            yield i, self.system.kernel(states[i : i + step])

    def __call__(self, states: Tensor, actions: Tensor | None = None) -> Tensor:
        """``[N, k]`` for given actions, ``[N, A, k]`` for every action."""
        parts = []
        hot = self.system.onehot  # [N_samples, A]
        for i, k in self._chunks(states):
            if actions is None:
                parts.append(
                    torch.stack([(k * hot[:, a]) @ self.coef for a in range(self.system.n_a)], 1)
                )
            else:
                same = hot[:, actions[i : i + len(k)].long()].T  # [n, N]
                parts.append((k * same) @ self.coef)
        return torch.cat(parts)

    def dot(self, states: Tensor, theta: Tensor) -> Tensor:
        """``theta^T mu(s, a)`` for every action, ``[N, A]`` (differentiable in theta)."""
        c = self.coef.to(theta.dtype) @ theta  # [N_samples]
        per = c.unsqueeze(-1) * self.system.onehot.to(theta.dtype)  # [N_samples, A]
        return torch.cat([k.to(theta.dtype) @ per for _, k in self._chunks(states)])


def _lstd_mu_dual(
    data: Transitions,
    phi: StateActionFeatures,
    xi: RewardFeatures,
    gamma: float,
    policy: Callable[[Tensor], Tensor] | None,
    ridge: float,
    system: KernelSystem | None,
) -> KernelFeatureExpectations:
    if policy is not None:
        system = KernelSystem.of(data, phi) if system is None else system.check(data)
        probs = policy(system.next_states_unique).to(torch.float64)[system.inv]  # [N, A]
        y = xi(data.states, data.actions).to(torch.float64)
    else:
        nxt = data.next_actions()
        keep = nxt.valid | data.terminated
        if not bool(keep.any()):
            raise ValueError(
                "on-policy LSTD-mu needs trajectories of at least two transitions "
                "(each pair (s, a), (s', a') comes from one trajectory)"
            )
        s, a, s2 = data.states[keep], data.actions[keep], data.next_states[keep]
        system = KernelSystem(phi, s, a, s2, data.terminated[keep])
        probs = nn_one_hot(nxt.actions[keep], phi.n_actions).to(torch.float64)
        y = xi(s, a).to(torch.float64)
    coef = torch.linalg.solve(system.matrix(probs, gamma, ridge), y)
    return KernelFeatureExpectations(system, coef, phi)


def mean_lstd_mu_dual(
    system: KernelSystem,
    data: Transitions,
    xi: RewardFeatures,
    gamma: float,
    policy: Tensor,
    *,
    ridge: float = 0.1,
) -> Tensor:
    """Off-policy LSTD-mu's ``mu^pi(rho) = mean_s sum_a pi(a|s) mu(s, a)`` (rho uniform) for a
    policy ``[S, A]``, ``[k]``, by the adjoint system: ``v^T A^{-1} Y = (A^{-T} v)^T Y``, one
    right-hand side instead of the k columns of Y."""
    pi = policy.to(torch.float64)
    probs = pi[system.next_states_unique][system.inv]  # [N, A]
    v = system.mean_weights(pi)
    z = torch.linalg.solve(system.matrix(probs, gamma, ridge).T, v)
    return _xi_dot(xi, data.states, data.actions, z)


def _lspi_dual(
    system: KernelSystem,
    phi: StateActionFeatures,
    rewards: Tensor,
    gamma: float,
    ridge: float,
    tol: float,
    max_iter: int,
) -> LSPIResult:
    from lfd_torch.setpolicy import greedy_policy

    r = rewards.to(torch.float64)
    k_u = system.kz[system.at_next][:, system.at_sample]  # [U, N]
    alpha = torch.zeros_like(r)
    q_u = torch.zeros(len(k_u), phi.n_actions, dtype=torch.float64, device=r.device)
    iterations, done = 0, False
    while iterations < max_iter:
        iterations += 1
        probs = greedy_policy(q_u.unsqueeze(0)).squeeze(0)  # [U, A]
        alpha_new = torch.linalg.solve(system.matrix(probs[system.inv], gamma, ridge), r)
        q_u = k_u @ (alpha_new.unsqueeze(-1) * system.onehot)
        d = alpha_new - alpha
        # ||F^T alpha' - F^T alpha|| = sqrt(d^T F F^T d): the feature-space stopping rule
        done = float((d @ (system.fft @ d)).clamp_min(0.0).sqrt()) < tol
        alpha = alpha_new
        if done:
            break
    return LSPIResult(system.primal(alpha), phi, iterations, done)
