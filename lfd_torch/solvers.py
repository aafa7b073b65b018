"""MDP solvers behind one interface, for the trajectory-matching IRL algorithms (SPEC section 7).

Proj, MWAL and MMP alternate "solve the MDP for a candidate reward" and "compare the feature
expectations of its policy with the expert's". How both are done depends on the setting:

- dynamics known: :class:`ExactSolver`, exact policy iteration with the model
  (:func:`~lfd_torch.mdp.solve`) and exact feature expectations;
- dynamics unknown: :class:`LSPISolver`, LSPI on D_R with the candidate reward recomputed at the
  samples, and off-policy LSTD-mu on D_R for the feature expectations.

Both answer for a tabular problem: a policy ``[S, A]`` over all states (uniform over the greedy set
of the solver's Q, SPEC section 6) and ``mu^pi(rho)``, the mean over all states (rho uniform) of
``sum_a pi(a|s) mu^pi(s, a)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, cast, runtime_checkable

import torch
from torch import Tensor

from lfd_torch.batch_rl import (
    DENSE_LIMIT,
    KernelSystem,
    LSPIResult,
    RewardFeatures,
    SampleSystem,
    lspi,
    lstd_mu,
    mean_lstd_mu_dual,
    use_dual,
)
from lfd_torch.data import Transitions
from lfd_torch.features import StateActionFeatures, StateFeatures, TabularFeatures
from lfd_torch.mdp import TabularMDP, fast_method, resolve_method, solve, solve_each
from lfd_torch.occupancy import (
    DENSE_KERNEL_MAX_STATES,
    exact_mean_feature_values,
    exact_mean_feature_values_each,
    occupancy,
)
from lfd_torch.setpolicy import greedy_policy

__all__ = [
    "RewardLike",
    "Solver",
    "ExactSolver",
    "LSPISolver",
    "solve_many",
    "feature_expectations_many",
    "lockstep_groups",
    "mean_feature_expectation",
    "RewardFeatureTable",
    "DENSE_LIMIT",
]

# A reward table [S, A], or a function (states, actions) -> [N] (e.g. theta^T xi(s, a)).
RewardLike = Tensor | Callable[[Tensor, Tensor], Tensor]


@runtime_checkable
class Solver(Protocol):
    """An MDP solver of a tabular problem; ``calls`` counts the calls of :meth:`solve`."""

    n_states: int
    n_actions: int
    calls: int

    def q(self, reward: RewardLike) -> Tensor:
        """The solver's estimate of ``Q*_reward`` at every (s, a), ``[S, A]``."""
        ...

    def solve(self, reward: RewardLike) -> Tensor:
        """The policy ``[S, A]`` uniform over the greedy set of :meth:`q` (counts a call)."""
        ...

    def feature_expectations(self, policy: Tensor) -> Tensor:
        """``mu^pi(rho)``, ``[k]``, of a policy ``[S, A]``."""
        ...


def mean_feature_expectation(policy: Tensor, mu_table: Tensor) -> Tensor:
    """``mu^pi(rho) = mean_s sum_a pi(a|s) mu(s, a)`` for ``mu_table [S, A, k]`` (rho uniform)."""
    return torch.einsum("sa,sak->k", policy.to(torch.float64), mu_table) / mu_table.shape[0]


def _reward_table(
    reward: RewardLike, n_states: int, n_actions: int, device: torch.device
) -> Tensor:
    if isinstance(reward, Tensor):
        if reward.shape != (n_states, n_actions):
            raise ValueError(
                f"a reward table must be [S, A] = [{n_states}, {n_actions}], got "
                f"{tuple(reward.shape)}; pass a function (states, actions) -> [N] otherwise"
            )
        table = reward.to(device=device, dtype=torch.float64)
    else:
        s = torch.arange(n_states, device=device).repeat_interleave(n_actions)
        a = torch.arange(n_actions, device=device).repeat(n_states)
        table = reward(s, a).to(torch.float64).reshape(n_states, n_actions)
    if not torch.isfinite(table).all():
        raise ValueError("the candidate reward contains NaN or inf")
    return table


class RewardFeatureTable:
    """The reward features ``xi(s, a)`` of every pair, ``[S, A, k]``, held implicitly: by the
    state basis ``psi`` and the kind (``state``: ``xi = psi(s)``; ``state-action``: ``psi(s) ⊗
    e_a``), for problems whose dense table would not fit (d = 4 tabular: 10^4 x 5 x 10^4
    float64, 4 GB). It answers what the trajectory-matching algorithms and :class:`ExactSolver`
    ask of the table (its ``shape``, ``min`` / ``max``, ``theta^T xi``, ``sum_s y_s sum_a pi(a|s)
    xi(s, a)``), a tabular basis by indexing (``theta^T xi(s, a) = theta[s]``), another a chunk
    of states at a time. :meth:`dense` gives the table itself (for small problems and tests).
    """

    dtype = torch.float64

    def __init__(
        self, psi: StateFeatures, n_states: int, n_actions: int, kind: str = "state"
    ) -> None:
        if kind not in ("state", "state-action"):
            raise ValueError(f"kind must be 'state' or 'state-action', got {kind!r}")
        self.psi, self.kind = psi, kind
        self.n_states, self.n_actions = int(n_states), int(n_actions)
        self.k = psi.dim * (n_actions if kind == "state-action" else 1)
        self.tabular = isinstance(psi, TabularFeatures)
        self.device = next(iter(psi.buffers()), torch.empty(0)).device
        self._step = max(1, 4_194_304 // max(1, psi.dim))  # states per [n, psi.dim] chunk

    @property
    def shape(self) -> torch.Size:
        return torch.Size((self.n_states, self.n_actions, self.k))

    def _chunks(self):
        all_states = torch.arange(self.n_states, device=self.device)
        for i in range(0, self.n_states, self._step):
            yield i, self.psi(all_states[i : i + self._step]).to(torch.float64)

    def _extreme(self, largest: bool) -> float:
        if self.tabular:  # one-hot rows: 1, and 0 unless there is one state
            values = [1.0] + ([0.0] if self.n_states > 1 else [])
        else:
            values = [float(f.max() if largest else f.min()) for _, f in self._chunks()]
        if self.kind == "state-action" and self.n_actions > 1:
            values.append(0.0)  # the other actions' blocks
        return max(values) if largest else min(values)

    def min(self) -> float:
        return self._extreme(False)

    def max(self) -> float:
        return self._extreme(True)

    def reward(self, theta: Tensor) -> Tensor:
        """``theta^T xi(s, a)`` at every pair, ``[S, A]``."""
        theta = theta.to(torch.float64)
        s, a = self.n_states, self.n_actions
        if self.kind == "state-action":
            if self.tabular:
                table = theta.reshape(s, a) + 0.0  # a copy (and +0.0 for -0.0, as a sum)
            else:
                w = theta.reshape(self.psi.dim, a)
                table = torch.cat([f @ w for _, f in self._chunks()])
            return table
        if self.tabular:
            r = theta + 0.0
        else:
            r = torch.cat([f @ theta for _, f in self._chunks()])
        return r.unsqueeze(-1).expand(s, a).contiguous()

    def weighted_sum(self, y: Tensor, policy: Tensor) -> Tensor:
        """``sum_s y_s sum_a pi(a|s) xi(s, a)``, ``[k]``, for state weights ``y`` ``[S]``."""
        pi = policy.to(torch.float64)
        yp = y.to(torch.float64).unsqueeze(-1) * pi  # [S, A]
        if self.kind == "state":
            yp = yp.sum(-1, keepdim=True)
        if self.tabular:
            return yp.flatten()  # feature j * A + a of state j (state kind: j)
        out = torch.zeros(self.psi.dim, yp.shape[-1], dtype=torch.float64, device=yp.device)
        for i, f in self._chunks():
            out += f.T @ yp[i : i + len(f)]
        return out.flatten()

    def dense(self) -> Tensor:
        """The table ``[S, A, k]`` itself."""
        all_states = torch.arange(self.n_states, device=self.device)
        f = self.psi(all_states).to(torch.float64)
        if self.kind == "state":
            return f.unsqueeze(1).expand(-1, self.n_actions, -1).contiguous()
        return StateActionFeatures(self.psi, self.n_actions)(all_states).to(torch.float64)


class ExactSolver:
    """Known dynamics: exact policy iteration and exact feature expectations.

    Args:
        mdp: the model (unbatched); its own reward is ignored.
        xi_table: the reward features ``xi(s, a)`` of every pair, ``[S, A, k]``, or a
            :class:`RewardFeatureTable` (feature expectations through the occupancy ``y``:
            ``sum_s y_s sum_a pi(a|s) xi(s, a)``, without the table).
    """

    def __init__(self, mdp: TabularMDP, xi_table: Tensor | RewardFeatureTable) -> None:
        if mdp.batch_shape:
            raise ValueError("ExactSolver takes one MDP, not a batch; loop over mdp[i]")
        if tuple(xi_table.shape[:2]) != (mdp.n_states, mdp.n_actions) or len(xi_table.shape) != 3:
            raise ValueError(
                f"xi_table must be [S, A, k] with S, A = {mdp.n_states}, {mdp.n_actions}, got "
                f"{tuple(xi_table.shape)}"
            )
        self.mdp = mdp
        self.xi_table = (
            xi_table
            if isinstance(xi_table, RewardFeatureTable)
            else xi_table.to(device=mdp.device, dtype=torch.float64)
        )
        self.n_states, self.n_actions = mdp.n_states, mdp.n_actions
        self.calls = 0
        self._last_actions: Tensor | None = None
        # Q* matters through its greedy sets only: the solves evaluate policies by the fastest
        # exact method (csr on CPU where auto would iterate), not auto's bit-exact one
        self._method = fast_method(mdp)
        # the dense kernel serves the dense feature expectations (up to 4096 states, where they
        # do not iterate): built on their first call, once for the run
        self._dense_kernel: Tensor | None = None

    @property
    def _dense(self) -> Tensor | None:
        dense_mu = (
            self.n_states <= DENSE_KERNEL_MAX_STATES and resolve_method(self.mdp) != "richardson"
        )
        if self._dense_kernel is None and dense_mu:
            self._dense_kernel = self.mdp.dense_transitions()
        return self._dense_kernel

    def q(self, reward: RewardLike) -> Tensor:
        table = _reward_table(reward, self.n_states, self.n_actions, self.mdp.device)
        # policy iteration from the last solution: the same Q* (it does not depend on the
        # start), in fewer iterations when the rewards of successive calls are close
        sol = solve(self.mdp, table, init=self._last_actions, method=self._method)
        self._last_actions = sol.policy.argmax(-1)
        return sol.q

    def solve(self, reward: RewardLike) -> Tensor:
        self.calls += 1
        return greedy_policy(self.q(reward))

    def feature_expectations(self, policy: Tensor) -> Tensor:
        # mu^pi(rho) = mean_s sum_a pi(a|s) mu^pi(s, a) = mean_s V^pi_xi(s): no [S, A, k] needed
        if isinstance(self.xi_table, RewardFeatureTable):
            y = occupancy(self.mdp, policy, dense=self._dense)
            return self.xi_table.weighted_sum(y, policy)
        return exact_mean_feature_values(self.mdp, policy, self.xi_table, dense=self._dense)


class LSPISolver:
    """Unknown dynamics: LSPI on the transitions D_R, off-policy LSTD-mu for ``mu^pi``.

    Each call recomputes the rewards at the samples, ``r_i = R(s_i, a_i)`` (for a linear reward
    ``theta^T xi(s_i, a_i)``), and runs LSPI from ``w = 0`` until ``||w' - w|| < tol`` or
    ``max_iter`` iterations (SPEC section 7). Its policy over all states is the greedy one of
    its Q at every state index.

    Args:
        data: D_R = D_E ∪ D_NE (states are integer indices).
        phi: the run's state-action basis (also the LSTD-mu basis).
        gamma: the discount.
        xi: reward features ``(states, actions) -> [N, k]``.
        n_states: the number of states (default: ``phi.psi.n_states``).
        ridge: LSTDQ's ridge (SPEC: 1e-3 to 0.1; 1e-2 by default).
        mu_ridge: LSTD-mu's ridge (SPEC section 7: 0.1).
        tol, max_iter: LSPI's stopping rule.
        dual: solve LSPI and LSTD-mu in the sample space (:class:`~lfd_torch.batch_rl.
            KernelSystem`); default: above :data:`~lfd_torch.batch_rl.DENSE_LIMIT` (d = 4).
    """

    def __init__(
        self,
        data: Transitions,
        phi: StateActionFeatures,
        gamma: float,
        xi: RewardFeatures,
        *,
        n_states: int | None = None,
        ridge: float = 1e-2,
        mu_ridge: float = 0.1,
        tol: float = 1e-2,
        max_iter: int = 30,
        dual: bool | None = None,
    ) -> None:
        n_states = phi.psi.n_states if n_states is None else n_states
        if n_states is None:
            raise ValueError("LSPISolver needs the number of states: pass n_states=...")
        if data.states.dtype.is_floating_point:
            raise ValueError("LSPISolver needs integer state indices (a tabular problem)")
        if ridge <= 0 or mu_ridge <= 0:
            raise ValueError(f"ridges must be > 0, got ridge={ridge}, mu_ridge={mu_ridge}")
        self.data, self.phi, self.gamma, self.xi = data, phi, float(gamma), xi
        self.n_states, self.n_actions = int(n_states), phi.n_actions
        self.ridge, self.mu_ridge, self.tol, self.max_iter = ridge, mu_ridge, tol, max_iter
        self.calls = 0
        self.last: LSPIResult | None = None
        self._all_states = torch.arange(self.n_states, device=data.states.device)
        # F^T F and the next-state aggregates of D_R (the sample kernels for a wide basis):
        # shared by every LSPI and LSTD-mu call
        self.dual = use_dual(phi, dual)
        self.system: SampleSystem | KernelSystem = (
            KernelSystem.of(data, phi) if self.dual else SampleSystem.of(data, phi)
        )

    def rewards_at_samples(self, reward: RewardLike) -> Tensor:
        """``r_i = R(s_i, a_i)`` on D_R, ``[N]``."""
        s, a = self.data.states, self.data.actions
        if isinstance(reward, Tensor):
            return _reward_table(reward, self.n_states, self.n_actions, s.device)[s, a]
        return reward(s, a).to(torch.float64)

    def q(self, reward: RewardLike) -> Tensor:
        r = self.rewards_at_samples(reward)
        if not torch.isfinite(r).all():
            raise ValueError("the candidate reward contains NaN or inf")
        self.last = lspi(
            self.data,
            self.phi,
            r,
            self.gamma,
            ridge=self.ridge,
            tol=self.tol,
            max_iter=self.max_iter,
            system=self.system,
        )
        return self.last.q(self._all_states)

    def solve(self, reward: RewardLike) -> Tensor:
        self.calls += 1
        return greedy_policy(self.q(reward))

    def feature_expectations(self, policy: Tensor) -> Tensor:
        pi = policy.to(device=self._all_states.device, dtype=torch.float64)
        if isinstance(self.system, KernelSystem):
            return mean_lstd_mu_dual(
                self.system, self.data, self.xi, self.gamma, pi, ridge=self.mu_ridge
            )
        mu = lstd_mu(
            self.data,
            self.phi,
            self.xi,
            self.gamma,
            policy=lambda s: pi[s],
            ridge=self.mu_ridge,
            system=self.system,
        )
        return mean_feature_expectation(pi, mu(self._all_states))


def _same_model(a: TabularMDP, b: TabularMDP) -> bool:
    """The same kernel and discount (the same tensors, or equal ones; rewards are ignored)."""
    pairs = ((a.next_states, b.next_states), (a.probs, b.probs), (a.gamma, b.gamma))
    return a is b or all(x is y or (x.shape == y.shape and torch.equal(x, y)) for x, y in pairs)


def lockstep_groups(solvers: Sequence[Solver]) -> list[list[int]]:
    """``solvers`` split into groups that :func:`solve_many` runs in lockstep: exact solvers of
    one model (the same kernel and discount) with dense reward feature tables of one shape;
    every other solver alone."""
    groups: list[list[int]] = []
    for i, solver in enumerate(solvers):
        if type(solver) is ExactSolver and isinstance(solver.xi_table, Tensor):
            for group in groups:
                first = solvers[group[0]]
                if (
                    type(first) is ExactSolver
                    and isinstance(first.xi_table, Tensor)
                    and first.xi_table.shape == solver.xi_table.shape
                    and _same_model(first.mdp, solver.mdp)
                ):
                    group.append(i)
                    break
            else:
                groups.append([i])
        else:
            groups.append([i])
    return groups


def solve_many(solvers: Sequence[Solver], rewards: Sequence[RewardLike]) -> list[Tensor]:
    """``[solver.solve(reward) for solver, reward in zip(solvers, rewards)]``, the same policies
    bit for bit; exact solvers of one model solve in lockstep (:func:`~lfd_torch.mdp.
    solve_each`: one batched evaluation program for the problems still iterating)."""
    if len(solvers) != len(rewards):
        raise ValueError(
            f"solve_many needs one reward per solver: {len(rewards)} for {len(solvers)}"
        )
    out: list[Tensor | None] = [None] * len(solvers)
    for group in lockstep_groups(solvers):
        if len(group) == 1:
            out[group[0]] = solvers[group[0]].solve(rewards[group[0]])
            continue
        exact = [cast(ExactSolver, solvers[i]) for i in group]
        mdp = exact[0].mdp
        tables = torch.stack(
            [_reward_table(rewards[i], mdp.n_states, mdp.n_actions, mdp.device) for i in group]
        )
        inits = [s._last_actions for s in exact]
        sols = solve_each(mdp, tables, init=inits, method=exact[0]._method)
        for i, solver, sol in zip(group, exact, sols, strict=True):
            solver.calls += 1
            solver._last_actions = sol.policy.argmax(-1)
            out[i] = greedy_policy(sol.q)
    return [p for p in out if p is not None]


def feature_expectations_many(
    solvers: Sequence[Solver], policies: Sequence[Tensor]
) -> list[Tensor]:
    """``[solver.feature_expectations(policy) for ...]``, the same numbers bit for bit; exact
    solvers of one model and equal reward feature tables in lockstep
    (:func:`~lfd_torch.occupancy.exact_mean_feature_values_each`)."""
    if len(solvers) != len(policies):
        raise ValueError(
            f"feature_expectations_many needs one policy per solver: {len(policies)} for "
            f"{len(solvers)}"
        )
    out: list[Tensor | None] = [None] * len(solvers)
    for group in lockstep_groups(solvers):
        first = solvers[group[0]]
        xi = first.xi_table if isinstance(first, ExactSolver) else None
        tables = [cast(ExactSolver, solvers[i]).xi_table for i in group] if xi is not None else []
        same = isinstance(xi, Tensor) and all(
            t is xi or (isinstance(t, Tensor) and torch.equal(t, xi)) for t in tables
        )
        if len(group) == 1 or not same:
            for i in group:
                out[i] = solvers[i].feature_expectations(policies[i])
            continue
        assert isinstance(first, ExactSolver) and isinstance(xi, Tensor)
        mus = exact_mean_feature_values_each(
            first.mdp, torch.stack([policies[i] for i in group]), xi, dense=first._dense
        )
        for i, mu in zip(group, mus, strict=True):
            out[i] = mu
    return [m for m in out if m is not None]
