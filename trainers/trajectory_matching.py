"""Trajectory matching IRL (Proj, MWAL, MMP): the loop they share (paper, Section V; SPEC 7).

These algorithms build a linear reward ``R_theta(s, a) = theta^T xi(s, a)`` whose optimal policies
have feature expectations ``mu^pi(rho)`` ever closer to the expert's ``mu_E(rho)``. Each of the
``n_iterations`` steps (paper: 10) solves one MDP for a candidate reward and measures the feature
expectations of its policy; the algorithms differ only in how they pick the next reward and
what they return, which are the hooks of :class:`TrajectoryMatchingTrainer`:

- :meth:`~TrajectoryMatchingTrainer.start`: initialise (may evaluate a first policy);
- :meth:`~TrajectoryMatchingTrainer.candidate`: the reward table to plan against at step t;
- :meth:`~TrajectoryMatchingTrainer.update`: take in the solver's policy and its ``mu``; return
  the feature expectations of the algorithm's current output (logged as ``train/feature_gap``);
- :meth:`~TrajectoryMatchingTrainer.outcome`: the final ``theta`` and, for Proj and MWAL, the
  mixture of the iterates' policies.

The MDP solver is the setting's (:mod:`lfd_torch.solvers`): exact with the model, LSPI on D_R
without it. Reward features are state-only by default, ``xi(s, a) = psi(s)`` (as SCIRL, SPEC 7),
or ``psi(s) ⊗ e_a``; ``psi`` is the run's basis, also used by LSPI and LSTD-mu.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:  # annotations only (3.11's typing has them; 3.10 is supported)
    from typing_extensions import Required, Unpack

import torch
from torch import Tensor, nn

from lfd_torch.batch_rl import DENSE_LIMIT, RewardFeatures, lstd_mu, monte_carlo_mu
from lfd_torch.data import Transitions
from lfd_torch.features import StateActionFeatures, StateFeatures, tabled
from lfd_torch.mdp import TabularMDP
from lfd_torch.solvers import (
    ExactSolver,
    LSPISolver,
    RewardFeatureTable,
    Solver,
    feature_expectations_many,
    lockstep_groups,
    solve_many,
)
from lfd_torch.trainers.base import Batch, FitResult, Trainer, TrainerOptions

__all__ = [
    "RewardFeatureKind",
    "ExpertMuMethod",
    "MatchingProblem",
    "Outcome",
    "TrajectoryMatchingRun",
    "TrajectoryMatchingTrainer",
    "fit_matching",
    "lockstep_matchable",
    "make_reward_features",
    "reward_feature_table",
    "reward_features_of",
    "expert_feature_expectations",
]

RewardFeatureKind = Literal["state", "state-action"]
ExpertMuMethod = Literal["lstd", "monte-carlo", "oracle"]


def make_reward_features(
    psi: StateFeatures, n_actions: int, kind: RewardFeatureKind = "state"
) -> RewardFeatures:
    """``xi(s, a) = psi(s)`` (``state``) or ``psi(s) ⊗ e_a`` (``state-action``), float64."""
    if kind == "state":
        return lambda states, actions: psi(states).to(torch.float64)
    if kind == "state-action":
        phi = StateActionFeatures(psi, n_actions)
        return lambda states, actions: phi(states, actions).to(torch.float64)
    raise ValueError(f"reward_features must be 'state' or 'state-action', got {kind!r}")


def reward_feature_table(
    xi: RewardFeatures, n_states: int, n_actions: int, device: torch.device | str = "cpu"
) -> Tensor:
    """``xi`` at every (s, a), ``[S, A, k]``."""
    s = torch.arange(n_states, device=device).repeat_interleave(n_actions)
    a = torch.arange(n_actions, device=device).repeat(n_states)
    return xi(s, a).to(torch.float64).reshape(n_states, n_actions, -1)


def reward_features_of(
    psi: StateFeatures,
    n_states: int,
    n_actions: int,
    kind: RewardFeatureKind = "state",
    *,
    implicit: bool | None = None,
) -> Tensor | RewardFeatureTable:
    """``xi`` over all pairs for the run: the dense table ``[S, A, k]`` of
    :func:`reward_feature_table` when it has at most :data:`~lfd_torch.batch_rl.DENSE_LIMIT`
    entries (d <= 3), else (or with ``implicit=True``) a
    :class:`~lfd_torch.solvers.RewardFeatureTable` that never builds it."""
    k = psi.dim * (n_actions if kind == "state-action" else 1)
    if implicit is None:
        implicit = n_states * n_actions * k > DENSE_LIMIT
    if implicit:
        return RewardFeatureTable(psi, n_states, n_actions, kind)
    device = next(iter(psi.buffers()), torch.empty(0)).device
    xi = make_reward_features(psi, n_actions, kind)
    return reward_feature_table(xi, n_states, n_actions, device)


def expert_feature_expectations(
    expert: Transitions,
    phi: StateActionFeatures,
    xi: RewardFeatures,
    gamma: float,
    *,
    method: Literal["lstd", "monte-carlo"] = "lstd",
    ridge: float = 0.1,
    dual: bool | None = None,
) -> Tensor:
    """``mu_E(rho)``: the mean over the expert's trajectory start states of its estimate at
    ``(s_0, a_0)`` (SPEC 7), by on-policy LSTD-mu on D_E or by Monte-Carlo sums. ``[k]``."""
    starts = expert.trajectory_starts()
    s0, a0 = expert.states[starts], expert.actions[starts]
    if method == "lstd":
        return lstd_mu(expert, phi, xi, gamma, ridge=ridge, dual=dual)(s0, a0).mean(0)
    if method == "monte-carlo":
        return monte_carlo_mu(expert, xi, gamma)[starts].mean(0)
    raise ValueError(f"method must be 'lstd' or 'monte-carlo', got {method!r}")


@dataclass
class MatchingProblem:
    """What the algorithm's hooks see: the solver, ``xi`` over all pairs ``[S, A, k]`` (a
    tensor, or for large problems a :class:`~lfd_torch.solvers.RewardFeatureTable` with the same
    ``shape``, ``device``, ``min()`` and ``max()``), the expert's ``mu_E(rho)`` ``[k]``, the data
    and the discount."""

    solver: Solver
    xi_table: Tensor | RewardFeatureTable
    mu_expert: Tensor
    batch: Batch

    @property
    def gamma(self) -> float:
        return float(self.batch.gamma)

    def reward(self, theta: Tensor) -> Tensor:
        """``R_theta = theta^T xi`` over all (s, a), ``[S, A]``."""
        if isinstance(self.xi_table, RewardFeatureTable):
            return self.xi_table.reward(theta)
        return self.xi_table @ theta


@dataclass
class Outcome:
    """An algorithm's answer: the reward parameters, and (Proj, MWAL) mixture weights ``[n]``
    over policies ``[n, S, A]``."""

    theta: Tensor
    weights: Tensor | None = None
    policies: Tensor | None = None


@dataclass
class TrajectoryMatchingRun:
    """The last run, kept on the trainer for inspection: every iterate's policy and ``mu``."""

    mu_expert: Tensor
    policies: list[Tensor] = field(default_factory=list)
    mus: list[Tensor] = field(default_factory=list)
    gaps: list[float] = field(default_factory=list)
    outcome: Outcome | None = None


class MatchingOptions(TrainerOptions, total=False):
    """:class:`TrajectoryMatchingTrainer`'s options, which Proj, MWAL and MMP pass on."""

    features: Required[StateFeatures]
    n_iterations: int
    reward_features: RewardFeatureKind
    expert_mu: ExpertMuMethod
    expert_policy: Tensor | None
    lspi_ridge: float
    mu_ridge: float
    lspi_tol: float
    lspi_max_iter: int
    implicit: bool | None


class TrajectoryMatchingTrainer(Trainer):
    """Base class of Proj, MWAL and MMP: exactly ``n_iterations`` solves of candidate rewards.

    Args:
        features: the run's state basis ``psi`` (reward features, LSPI and LSTD-mu basis).
        n_iterations: MDP solves in the loop (paper: 10). MMP's output policy costs one more.
        reward_features: ``state`` (``xi = psi(s)``, default) or ``state-action``.
        expert_mu: ``lstd`` (LSTD-mu on D_E, default), ``monte-carlo``, or ``oracle`` (exact
            ``mu`` of ``expert_policy`` with the model: for tests only).
        expert_policy: ``[S, A]``, only for ``expert_mu="oracle"``.
        lspi_ridge: LSTDQ's ridge when the dynamics are unknown (SPEC: 1e-3 to 0.1).
        mu_ridge: LSTD-mu's ridge (expert and, off-policy, candidate policies; SPEC: 0.1).
        lspi_tol, lspi_max_iter: LSPI's stopping rule (SPEC: 1e-2, 30).
        implicit: hold ``xi`` over all pairs implicitly and solve LSTD in the sample space
            (:class:`~lfd_torch.solvers.RewardFeatureTable`, :class:`~lfd_torch.batch_rl.
            KernelSystem`); default: above :data:`~lfd_torch.batch_rl.DENSE_LIMIT` entries (d = 4
            Garnets), the same results up to rounding in memory of the size of the data.
        **kwargs: the :class:`~lfd_torch.trainers.base.Trainer` options (seed, device, logger, ...).
    """

    name = "trajectory-matching"

    def __init__(
        self,
        *,
        features: StateFeatures,
        n_iterations: int = 10,
        reward_features: RewardFeatureKind = "state",
        expert_mu: ExpertMuMethod = "lstd",
        expert_policy: Tensor | None = None,
        lspi_ridge: float = 1e-2,
        mu_ridge: float = 0.1,
        lspi_tol: float = 1e-2,
        lspi_max_iter: int = 30,
        implicit: bool | None = None,
        **kwargs: Unpack[TrainerOptions],
    ) -> None:
        super().__init__(**kwargs)
        if n_iterations < 1:
            raise ValueError(f"n_iterations must be >= 1, got {n_iterations}")
        if reward_features not in ("state", "state-action"):
            raise ValueError(
                f"reward_features must be 'state' or 'state-action', got {reward_features!r}"
            )
        if expert_mu not in ("lstd", "monte-carlo", "oracle"):
            raise ValueError(
                f"expert_mu must be 'lstd', 'monte-carlo' or 'oracle', got {expert_mu!r}"
            )
        if (expert_mu == "oracle") != (expert_policy is not None):
            raise ValueError("expert_policy=... goes with expert_mu='oracle', and only with it")
        self.features = features
        self.n_iterations = n_iterations
        self.reward_features = reward_features
        self.expert_mu = expert_mu
        self.expert_policy = expert_policy
        self.lspi_ridge, self.mu_ridge = lspi_ridge, mu_ridge
        self.lspi_tol, self.lspi_max_iter = lspi_tol, lspi_max_iter
        self.implicit = implicit
        self.last_run: TrajectoryMatchingRun | None = None

    # ------------------------------------------------------------------ hooks
    def start(self, problem: MatchingProblem) -> None:
        """Initialise the algorithm's state before the first solve."""

    def candidate(self, t: int, problem: MatchingProblem) -> Tensor:
        """The reward table ``[S, A]`` to solve at step ``t`` (1-based)."""
        raise NotImplementedError

    def update(self, t: int, policy: Tensor, mu: Tensor, problem: MatchingProblem) -> Tensor:
        """Take in step ``t``'s policy and its ``mu^pi(rho)``; return the feature expectations
        of the current output (the mixture's for Proj and MWAL)."""
        raise NotImplementedError

    def outcome(self, problem: MatchingProblem) -> Outcome:
        """The final ``theta`` (and mixture)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ the loop
    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> None:
        return None  # nothing to optimise by gradient: the work is in finish

    def problem(self, batch: Batch, mdp: TabularMDP | None) -> MatchingProblem:
        """The setting's solver and ``mu_E``: exact with the model, LSPI / LSTD-mu without."""
        n_states = batch.n_states or (mdp.n_states if mdp is not None else None)
        if n_states is None:
            raise ValueError(f"{self.name} needs a tabular problem: set Batch.n_states")
        psi = self.features.to(self.device)
        if self.implicit or self.implicit is None and n_states * psi.dim > DENSE_LIMIT // 5:
            psi = tabled(psi)  # d = 4 RBF: psi at every state once, not once per solve
        phi = StateActionFeatures(psi, batch.n_actions)
        xi = make_reward_features(psi, batch.n_actions, self.reward_features)
        xi_table = reward_features_of(
            psi, n_states, batch.n_actions, self.reward_features, implicit=self.implicit
        )
        dual = self.implicit  # the sample-space LSTD (by default: above the limit, d = 4)
        solver: Solver
        if mdp is not None:
            solver = ExactSolver(mdp, xi_table)
        else:
            solver = LSPISolver(
                batch.transitions,
                phi,
                batch.gamma,
                xi,
                n_states=n_states,
                ridge=self.lspi_ridge,
                mu_ridge=self.mu_ridge,
                tol=self.lspi_tol,
                max_iter=self.lspi_max_iter,
                dual=dual,
            )
        if self.expert_mu == "oracle":
            if mdp is None or self.expert_policy is None:
                raise ValueError("expert_mu='oracle' needs the model: fit(batch, mdp=...)")
            pi_e = self.expert_policy.to(mdp.device)
            mu_e = ExactSolver(mdp, xi_table).feature_expectations(pi_e)
        else:
            mu_e = expert_feature_expectations(
                batch.expert,
                phi,
                xi,
                batch.gamma,
                method=self.expert_mu,
                ridge=self.mu_ridge,
                dual=dual,
            )
        return MatchingProblem(solver, xi_table, mu_e, batch)

    def finish(self, score: nn.Module | None, batch: Batch, mdp: TabularMDP | None) -> FitResult:
        return fit_matching([self], [self.problem(batch, mdp)])[0]


def lockstep_matchable(trainer: Trainer) -> bool:
    """Whether :func:`fit_matching` can run ``trainer`` beside others: a trajectory-matching
    trainer whose loop (``finish``) and setting (``problem``) are the base class's (its hooks
    may be anyone's)."""
    return (
        isinstance(trainer, TrajectoryMatchingTrainer)
        and type(trainer).finish is TrajectoryMatchingTrainer.finish
        and type(trainer).problem is TrajectoryMatchingTrainer.problem
    )


def _share_feature_tables(problems: Sequence[MatchingProblem]) -> None:
    """Give problems with equal dense ``xi`` tables one tensor (the same values), so that the
    lockstep solvers see at once that they share it."""
    shared: list[Tensor] = []
    for problem in problems:
        xi = problem.xi_table
        if not isinstance(xi, Tensor):
            continue
        same = next(
            (t for t in shared if t is xi or (t.shape == xi.shape and torch.equal(t, xi))), None
        )
        if same is None:
            shared.append(xi)
            continue
        problem.xi_table = same
        solver = problem.solver
        if isinstance(solver, ExactSolver) and solver.xi_table is xi:
            solver.xi_table = same


def fit_matching(
    trainers: Sequence[TrajectoryMatchingTrainer], problems: Sequence[MatchingProblem]
) -> list[FitResult]:
    """The loop of :class:`TrajectoryMatchingTrainer`, for ``trainers[i]`` on ``problems[i]``,
    in lockstep: step ``t`` of every trainer, then step ``t + 1``. Each trainer's hooks see its
    own problem only; the solves and feature expectations of a step go to
    :func:`~lfd_torch.solvers.solve_many` and :func:`~lfd_torch.solvers.
    feature_expectations_many`, which run exact solvers of one model as one batched program.
    Every result is the one the trainer's own fit gives, bit for bit (``tests/trainers/
    test_matching_lockstep.py``). The trainers must have the same ``n_iterations``."""
    if len(trainers) != len(problems):
        raise ValueError(
            f"fit_matching needs one problem per trainer: {len(problems)} for {len(trainers)}"
        )
    if not trainers:
        return []
    if len({t.n_iterations for t in trainers}) > 1:
        raise ValueError("fit_matching runs trainers of one n_iterations in lockstep")
    _share_feature_tables(problems)
    groups = lockstep_groups([p.solver for p in problems])
    if len(groups) > 1:
        # only the solvers of a group batch; the others (LSPI) run their loops one by one,
        # which keeps each one's data in cache (interleaved, they ran about 5% slower)
        results: list[FitResult | None] = [None] * len(trainers)
        for group in groups:
            fitted = _fit_lockstep([trainers[i] for i in group], [problems[i] for i in group])
            for i, result in zip(group, fitted, strict=True):
                results[i] = result
        return [r for r in results if r is not None]
    return _fit_lockstep(trainers, problems)


def _fit_lockstep(
    trainers: Sequence[TrajectoryMatchingTrainer], problems: Sequence[MatchingProblem]
) -> list[FitResult]:
    """:func:`fit_matching`'s loop over one group of problems, step by step."""
    runs = []
    for trainer, problem in zip(trainers, problems, strict=True):
        trainer.last_run = TrajectoryMatchingRun(problem.mu_expert)
        trainer.start(problem)
        runs.append(trainer.last_run)
    solvers = [p.solver for p in problems]
    histories: list[list[dict[str, float]]] = [[] for _ in trainers]
    for t in range(1, trainers[0].n_iterations + 1):
        rewards = [tr.candidate(t, p) for tr, p in zip(trainers, problems, strict=True)]
        policies = solve_many(solvers, rewards)
        mus = feature_expectations_many(solvers, policies)
        for i, (trainer, problem) in enumerate(zip(trainers, problems, strict=True)):
            policy, mu, run = policies[i], mus[i], runs[i]
            current = trainer.update(t, policy, mu, problem)
            row = {
                "step": float(t),
                "train/feature_gap": float((problem.mu_expert - current).norm()),
                "train/iterate_gap": float((problem.mu_expert - mu).norm()),
            }
            run.policies.append(policy)
            run.mus.append(mu)
            run.gaps.append(row["train/feature_gap"])
            histories[i].append(row)
            trainer.logger.scalars({k: v for k, v in row.items() if k != "step"}, t)
    outs = [tr.outcome(p) for tr, p in zip(trainers, problems, strict=True)]
    rewards = [p.reward(out.theta) for p, out in zip(problems, outs, strict=True)]
    # MMP's output policy: the greedy policy of the reward's Q* (one more solve)
    greedy = [i for i, out in enumerate(outs) if out.weights is None or out.policies is None]
    solved = solve_many([solvers[i] for i in greedy], [rewards[i] for i in greedy])
    final = dict(zip(greedy, solved, strict=True))
    results = []
    for i, (problem, out, run) in enumerate(zip(problems, outs, runs, strict=True)):
        run.outcome = out
        if out.weights is not None and out.policies is not None:
            policy = torch.einsum("n,nsa->sa", out.weights, out.policies)
        else:
            policy = final[i]
        metrics = {
            "feature_gap": run.gaps[-1],
            "min_feature_gap": min(run.gaps),
            "solver_calls": float(problem.solver.calls),
        }
        results.append(
            FitResult(
                score=None,
                policy=policy,
                reward=rewards[i],
                metrics=metrics,
                history=histories[i],
                # the application scores the per-episode mixture as T_mixture (lfd_torch.train)
                # MMP: its T is the reward's (re-optimised with the true model); the policy of
                # its last solve (under the setting's solver: LSPI without the model) is T_solver
                policy_suffix="_mixture_stationary" if out.weights is not None else "_solver",
            )
        )
    return results
