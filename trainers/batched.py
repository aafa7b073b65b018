"""Many fits, one program: :func:`fit_many` runs the torch loop of many problems together.

A sweep unit fits the same learner on the six data sets of its H_E grid (or more). One by one,
each of the 300 steps of each fit pays torch's per-operation overhead for a small problem; here
the scores of all the problems carry a leading problem dimension ``P`` through the data term,
the constraint and the normalised subgradient, so a step costs about as much for all of them as
for one. The expert pairs are counted once per distinct ``(s, a)`` (the large-margin term of a
tabular problem depends on the counts only).

Each problem's result is the one :meth:`Trainer.fit` gives, to rounding: the same objective per
problem (summed in another order), the same subgradients (torch's ``amax`` splits the gradient
evenly among tied maxima in both), the same step ``alpha_t g / ||g||`` with each problem's own
norm, the same best-iterate rule. ``tests/trainers/test_batched.py`` checks it against
:meth:`fit`. A normalised subgradient amplifies rounding where the criterion has kinks at
exact zeros: linear RCAL's sampled penalty ``|r_j|``, where a rounding difference turns a
subgradient 0 into +-1, so its path may part from :meth:`fit`'s after some steps
(docs/benchmarks.md: 7 of 84 figure-8 records moved).

What runs batched: :class:`~lfd_torch.trainers.classif.ClassifTrainer` and
:class:`~lfd_torch.trainers.rcal.RCALTrainer` with a :class:`~lfd_torch.scores.LinearScore`,
and :class:`~lfd_torch.trainers.scirl.SCIRLTrainer` (LSTD-mu), on tabular problems, with the
normalised subgradient, full batch, no patience, no logger, and constraints among RCAL's L1
sparsity, :class:`~lfd_torch.trainers.constraints.L2Reward` and
:class:`~lfd_torch.trainers.constraints.StateOnlyReward`, with constant weights. Any other
trainer (a user's subclass included) is fitted by its own :meth:`fit`, so :func:`fit_many` is
always correct and fast where it can be.

Proj, MWAL and MMP (any :class:`~lfd_torch.trainers.trajectory_matching.TrajectoryMatchingTrainer`
that keeps the base class's loop; its hooks may be a user's) run in lockstep instead
(:func:`~lfd_torch.trainers.trajectory_matching.fit_matching`): step t of every fit, then step
t + 1, the exact solves and feature expectations of one model as one batched program. Their
results are their own fits' bit for bit (``tests/trainers/test_matching_lockstep.py``); LSPI's
solves (no model) still run one problem at a time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from lfd_torch.data import Batch
from lfd_torch.features import TabularFeatures
from lfd_torch.mdp import TabularMDP, j_star
from lfd_torch.scores import LinearScore
from lfd_torch.trainers.base import FitResult, GradientTrainer, Trainer, _Run
from lfd_torch.trainers.classif import ClassifTrainer
from lfd_torch.trainers.constraints import L1Sparsity, L2Reward, StateOnlyReward
from lfd_torch.trainers.rcal import RCALTrainer
from lfd_torch.trainers.scirl import SCIRLScore, SCIRLTrainer
from lfd_torch.trainers.trajectory_matching import (
    TrajectoryMatchingTrainer,
    fit_matching,
    lockstep_matchable,
)

__all__ = ["fit_many", "batchable"]

Evaluate = Callable[[Tensor], dict[str, float]]

# the reward priors the program computes (constant weights), by their constraint class
_PRIOR_KINDS = {L1Sparsity: "l1", L2Reward: "l2", StateOnlyReward: "state_only"}


def batchable(trainer: Trainer) -> bool:
    """Whether :func:`fit_many` can run ``trainer``'s loop batched (else it calls ``fit``)."""
    if type(trainer) not in (ClassifTrainer, RCALTrainer, SCIRLTrainer):
        return False  # a subclass may change any hook
    assert isinstance(trainer, GradientTrainer)
    if trainer.optimizer != "subgradient" or trainer.batch_size is not None:
        return False
    if trainer.patience is not None or trainer.logger.enabled:
        return False
    if type(trainer) is SCIRLTrainer and (
        trainer.expert_mu != "lstd" or any(callable(w) or w != 0 for _, w in trainer.constraints)
    ):
        return False  # the program's SCIRL is the large margin alone
    for constraint, weight in trainer.constraints:
        if type(constraint) not in _PRIOR_KINDS or callable(weight):
            return False
    return trainer.device.type == "cpu" or trainer.device.type == "cuda"


def fit_many(
    trainers: Sequence[Trainer],
    batches: Sequence[Batch],
    *,
    mdps: Sequence[TabularMDP | None] | None = None,
    evaluates: Sequence[Evaluate | None] | None = None,
) -> list[FitResult]:
    """``[trainers[i].fit(batches[i], mdp=mdps[i], evaluate=evaluates[i])]``, with the torch
    loops of the fits that can share one (:func:`batchable`, same class, settings, basis and
    model) run as one batched program, and the trajectory-matching fits of one
    ``n_iterations`` in lockstep. Each result's ``seconds`` counts its own work and its share
    of the batched loop."""
    n = len(trainers)
    mdps = [None] * n if mdps is None else list(mdps)
    evaluates = [None] * n if evaluates is None else list(evaluates)
    if not (len(batches) == len(mdps) == len(evaluates) == n):
        raise ValueError(
            f"fit_many needs one batch, mdp and evaluate per trainer: got {n} trainers, "
            f"{len(batches)} batches, {len(mdps)} mdps, {len(evaluates)} evaluates"
        )
    if len({id(t) for t in trainers}) != n:
        raise ValueError("fit_many needs distinct trainer objects (a trainer keeps its last fit)")
    results: list[FitResult | None] = [None] * n
    runs: dict[int, _Run] = {}
    groups: dict[Any, list[int]] = {}
    gradient: dict[int, GradientTrainer] = {}
    bases: list[Tensor] = []  # the distinct non-tabular bases of the fits (_basis_table)
    matching: dict[int, list[int]] = {}  # trajectory-matching fits by n_iterations
    for i, (trainer, batch) in enumerate(zip(trainers, batches, strict=True)):
        if lockstep_matchable(trainer) and batch.n_states is not None:
            assert isinstance(trainer, TrajectoryMatchingTrainer)
            runs[i] = trainer._begin(batch, mdps[i], evaluates[i])
            matching.setdefault(trainer.n_iterations, []).append(i)
            continue
        if not batchable(trainer) or batch.n_states is None:
            results[i] = trainer.fit(batch, mdp=mdps[i], evaluate=evaluates[i])
            continue
        assert isinstance(trainer, GradientTrainer)  # batchable: Classif, RCAL or SCIRL
        gradient[i] = trainer
        run = trainer._begin(batch, mdps[i], evaluates[i])
        runs[i] = run
        if not run.optimises:
            results[i] = trainer._end(run)
            continue
        if not _batchable_score(run):  # e.g. a float32 score: the trainer's own loop
            trainer._loop(run)
            results[i] = trainer._end(run)
            continue
        groups.setdefault(_group_key(trainer, run, bases), []).append(i)
    for members in groups.values():
        start = time.perf_counter()
        program = _Program([gradient[i] for i in members], [runs[i] for i in members])
        program.run()
        share = (time.perf_counter() - start) / len(members)
        for i in members:
            runs[i].shared_seconds = share
            results[i] = trainers[i]._end(runs[i])
    for members in matching.values():
        _fit_matching([trainers[i] for i in members], [runs[i] for i in members], results, members)
    assert all(r is not None for r in results)
    return [r for r in results if r is not None]


def _fit_matching(
    trainers: list[Trainer], runs: list[_Run], results: list[FitResult | None], where: list[int]
) -> None:
    """Proj, MWAL and MMP fits in lockstep (:func:`~lfd_torch.trainers.trajectory_matching.
    fit_matching`: exact solves of one model as one batched program), each result the one its
    own ``fit`` gives; each fit's seconds count its own setup and its share of the loop."""
    matchers = [t for t in trainers if isinstance(t, TrajectoryMatchingTrainer)]
    assert len(matchers) == len(trainers)
    start = time.perf_counter()
    problems = [t.problem(r.batch, r.mdp) for t, r in zip(matchers, runs, strict=True)]
    fitted = fit_matching(matchers, problems)
    share = (time.perf_counter() - start) / len(trainers)
    for trainer, run, result, i in zip(matchers, runs, fitted, where, strict=True):
        run.shared_seconds = share
        results[i] = trainer._end(run, result)


def _first_of_each(values: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The distinct ``values``, the position of each one's first occurrence and its count."""
    distinct, inverse, counts = torch.unique(values, return_inverse=True, return_counts=True)
    order = torch.arange(len(values), device=values.device)
    first = torch.full_like(distinct, len(values)).scatter_reduce(0, inverse, order, reduce="amin")
    return distinct, first, counts.to(torch.float64)


def _tie_split(values: Tensor, top: Tensor, keepdim: bool = False) -> Tensor:
    """The subgradient of ``values.amax(-1)`` (``top``): ``1 / count`` on each maximum, as
    torch's ``amax`` backward splits it."""
    mask = (values == (top if keepdim else top.unsqueeze(-1))).to(values.dtype)
    return mask / mask.sum(-1, keepdim=True)


def _group_key(trainer: GradientTrainer, run: _Run, bases: list[Tensor]) -> tuple[Any, ...]:
    """Fits that can share a program: same class, loop settings, problem sizes, model, parameter
    shape and (for linear scores over a non-tabular basis) the same basis table."""
    batch = run.batch
    assert isinstance(run.score, LinearScore | SCIRLScore)  # _batchable_score
    weights = tuple(
        (type(c).__name__, float(w))  # type: ignore[arg-type]  # batchable: constant weights
        for c, w in trainer.constraints
    )
    basis: tuple[Any, ...] = (tuple(run.score.theta.shape),)
    if isinstance(run.score, LinearScore) and not isinstance(run.score.features, TabularFeatures):
        basis += (_basis_table(run.score, batch.n_states, bases),)
    return (
        type(trainer),
        trainer.gradient_steps(),
        trainer.lr,
        trainer.margin,
        weights,
        str(trainer.device),
        batch.n_states,
        batch.n_actions,
        float(batch.gamma),
        _model_key(run.mdp) if any(w for _, w in weights) else None,
        basis,
    )


def _basis_table(score: LinearScore, n_states: int | None, bases: list[Tensor]) -> int:
    """An index into ``bases`` (the tables ``psi`` over all states seen so far in one
    :func:`fit_many` call) naming this score's: equal tables, of any features objects (a fit
    works on a copy of its score), get one index, so that a group shares one basis."""
    assert n_states is not None
    states = torch.arange(n_states, device=score.theta.device)
    with torch.no_grad():
        psi = score.features(states).to(score.theta.dtype)
    for i, known in enumerate(bases):
        if known.shape == psi.shape and torch.equal(known, psi):
            return i
    bases.append(psi)
    return len(bases) - 1


def _model_key(mdp: TabularMDP | None) -> tuple[Any, ...] | None:
    """The same model, whichever ``TabularMDP`` object holds it (``.to`` makes a new one)."""
    if mdp is None:
        return None
    return (
        mdp.next_states.data_ptr(),
        mdp.probs.data_ptr(),
        tuple(mdp.next_states.shape),
        tuple(mdp.gamma.reshape(-1).tolist()),
    )


def _batchable_score(run: _Run) -> bool:
    """The score :meth:`Trainer.build_score` made is one the program handles (float64)."""
    score = run.score
    if isinstance(score, LinearScore | SCIRLScore):
        return len(run.params) == 1 and score.theta.dtype == torch.float64
    return False


class _Program:
    """The batched torch loop of one group (see the module docstring)."""

    def __init__(self, trainers: list[GradientTrainer], runs: list[_Run]) -> None:
        self.trainers, self.runs = trainers, runs
        first, run0 = trainers[0], runs[0]
        assert run0.batch.n_states is not None  # fit_many batches tabular problems only
        self.n_states: int = run0.batch.n_states
        self.n_actions: int = run0.batch.n_actions
        self.gamma = run0.batch.gamma
        self.device = first.device
        self.margin = first.margin
        # the reward priors on J*Q: (kind, weight) with kind l1, l2 or state_only
        self.priors = [
            (_PRIOR_KINDS[type(c)], float(w))  # type: ignore[arg-type]
            for c, w in first.constraints
            if float(w) != 0  # type: ignore[arg-type]
        ]
        self.mdp = run0.mdp
        self.steps = first.gradient_steps()
        self.scale = first.loop_lr()  # the subgradient's: lr in both of RCAL's phases
        self.scirl = type(first) is SCIRLTrainer
        # the margin matrix l(a_E, b): margin where b != a_E
        eye = torch.eye(self.n_actions, dtype=torch.float64, device=self.device)
        self.margins = self.margin * (1.0 - eye)
        if self.scirl:
            self._setup_scirl()
        else:
            self._setup_linear()

    # ------------------------------------------------------------------ linear scores
    def _setup_linear(self) -> None:
        s, a = self.n_states, self.n_actions
        scores = [r.score for r in self.runs]
        linear = [sc for sc in scores if isinstance(sc, LinearScore)]
        assert len(linear) == len(scores)
        self.theta = torch.stack([sc.theta.detach() for sc in linear]).clone()  # [P, k, A]
        features = linear[0].features
        self.tabular = isinstance(features, TabularFeatures)
        if not self.tabular:
            states = torch.arange(s, device=self.device)
            self.psi = features(states).to(self.theta.dtype)  # [S, k]
        # expert pairs counted per (s, a), over N_E: the large margin is sum c (max - Q)
        counts = []
        for run in self.runs:
            e = run.batch.expert
            flat = e.states.long() * a + e.actions.long()
            c = torch.bincount(flat, minlength=s * a).to(torch.float64) / len(flat)
            counts.append(c.reshape(s, a))
        self.counts = torch.stack(counts)  # [P, S, A]
        if self.priors and self.mdp is None:
            self._setup_sampled()
        if self.priors and self.mdp is not None:
            mdp = self.mdp
            self.next_flat = mdp.next_states.reshape(-1).to(self.device)  # [S A B]
            self.probs = mdp.probs.to(torch.float64)  # [S, A, B]
            self.model_gamma = float(mdp.gamma.reshape(-1)[0])

    def _setup_sampled(self) -> None:
        """D_R of each problem as padded index rows with weights 1 / N_R (0: padding)."""
        a = self.n_actions
        rows = [r.batch.transitions for r in self.runs]
        width = max(len(t) for t in rows)
        p = len(rows)
        self.sa = torch.zeros(p, width, dtype=torch.long, device=self.device)
        self.next = torch.zeros(p, width, dtype=torch.long, device=self.device)
        self.terminal = torch.zeros(p, width, dtype=torch.bool, device=self.device)
        self.row_weight = torch.zeros(p, width, dtype=torch.float64, device=self.device)
        for i, t in enumerate(rows):
            m = len(t)
            self.sa[i, :m] = t.states.long() * a + t.actions.long()
            self.next[i, :m] = t.next_states.long()
            if t.terminated is not None:
                self.terminal[i, :m] = t.terminated
            self.row_weight[i, :m] = 1.0 / m
        if any(kind == "state_only" for kind, _ in self.priors):
            # the state of each row, padding rows in a group of their own (index S)
            self.row_state = torch.full((p, width), self.n_states, dtype=torch.long)
            for i, t in enumerate(rows):
                self.row_state[i, : len(t)] = t.states.long()
            self.row_state = self.row_state.to(self.device)
            ones = (self.row_weight > 0).to(torch.float64)
            self.group_size = (
                torch.zeros(p, self.n_states + 1, dtype=torch.float64)
                .to(self.device)
                .scatter_add_(1, self.row_state, ones)
                .clamp_min(1.0)
            )

    def _table(self, theta: Tensor) -> Tensor:
        return theta if self.tabular else self.psi @ theta  # [P, S, A]

    def _linear_objective(self, theta: Tensor) -> Tensor:
        q = self._table(theta)
        # max_b (Q(s, b) + l(a, b)) for every (s, a): [P, S, A(a_E), A(b)] -> [P, S, A]
        lifted = (q.unsqueeze(-2) + self.margins).amax(-1)
        total = ((lifted - q) * self.counts).sum((-2, -1))
        if self.priors:
            r = j_star(self.mdp, q) if self.mdp is not None else self._sampled_residual(q)
            for kind, weight in self.priors:
                total = total + weight * self._prior(kind, r)
        return total

    def _sampled_residual(self, q: Tensor, v: Tensor | None = None) -> Tensor:
        """``r_j = Q(s_j, a_j) - gamma (1 - terminated_j) max_b Q(s'_j, b)`` on each problem's
        rows of D_R, ``[P, R]``; ``v`` is ``max_b Q`` when it is at hand."""
        p = q.shape[0]
        q_sa = q.reshape(p, -1).gather(1, self.sa)
        v_next = (q.amax(-1) if v is None else v).gather(1, self.next)
        v_next = torch.where(self.terminal, torch.zeros_like(v_next), v_next)
        return q_sa - self.gamma * v_next

    def _prior(self, kind: str, r: Tensor) -> Tensor:
        """A prior's penalty ``[P]`` on the implied reward, as its constraint class computes
        it (through autograd: the reference of :meth:`_prior_step`)."""
        if kind == "l1":
            return self._mean(r.abs())
        if kind == "l2":
            return self._mean(r.pow(2))
        if self.mdp is not None:  # state_only, exact
            return self._mean((r - r.mean(-1, keepdim=True)).abs())
        return self._mean((r - self._group_mean(r)).abs())

    def _mean(self, x: Tensor) -> Tensor:
        """The mean over (s, a) (exact) or over each problem's rows of D_R (sampled)."""
        if self.mdp is not None:
            return x.mean((-2, -1))
        return (x * self.row_weight).sum(-1)

    def _group_mean(self, r: Tensor) -> Tensor:
        """Each row's mean of ``r`` over the rows of D_R that share its state."""
        sums = torch.zeros_like(self.group_size).scatter_add(1, self.row_state, r)
        return (sums / self.group_size).gather(1, self.row_state)

    def _linear_step(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """The objective ``[P]`` and its subgradient, written out (autograd's, to rounding:
        ``amax`` splits evenly among ties, ``|x|`` has slope ``sign(x)``). Without autograd a
        step costs a fraction of one: torch's backward pass is most of a small problem's step."""
        q = self._table(theta)
        lifted_all = q.unsqueeze(-2) + self.margins  # [P, S, A(a_E), A(b)]
        lifted = lifted_all.amax(-1)
        total = ((lifted - q) * self.counts).sum((-2, -1))
        ties = _tie_split(lifted_all, lifted)
        grad_q = (self.counts.unsqueeze(-1) * ties).sum(-2) - self.counts
        if self.priors:
            pen, grad_pen = self._priors_step(q)
            total = total + pen
            grad_q = grad_q + grad_pen
        if self.tabular:
            return total, grad_q
        return total, self.psi.transpose(0, 1) @ grad_q

    def _priors_step(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """The weighted priors ``[P]`` on ``J*Q`` (exact, with the model, or sampled on D_R) and
        their subgradient in ``Q``: each prior's slope in the reward, summed, sent back once
        through ``r = Q - gamma P max Q``."""
        p, s, a = q.shape
        v = q.amax(-1)  # [P, S]
        v_ties = _tie_split(q, v)
        if self.mdp is not None:
            expect = (v[:, self.next_flat].reshape(p, s, a, -1) * self.probs).sum(-1)
            r = q - self.model_gamma * expect
        else:
            r = self._sampled_residual(q, v)
        total = torch.zeros(p, dtype=q.dtype, device=q.device)
        g_r = torch.zeros_like(r)
        for kind, weight in self.priors:
            pen, g = self._prior_step(kind, r)
            total = total + weight * pen
            g_r = g_r + weight * g
        if self.mdp is not None:
            # back through the expectation: every (s, a, b) sends g_r(s, a) probs to next
            sent = (g_r.unsqueeze(-1) * self.probs).reshape(p, -1)
            g_v = torch.zeros(p, s, dtype=q.dtype, device=q.device).index_add_(
                1, self.next_flat, sent
            )
            return total, g_r - self.model_gamma * g_v.unsqueeze(-1) * v_ties
        g_q = torch.zeros_like(q.reshape(p, -1)).scatter_add_(1, self.sa, g_r)
        g_next = torch.where(self.terminal, torch.zeros_like(g_r), g_r)
        g_v = torch.zeros_like(v).scatter_add_(1, self.next, g_next)
        return total, g_q.reshape(p, s, a) - self.gamma * g_v.unsqueeze(-1) * v_ties

    def _prior_step(self, kind: str, r: Tensor) -> tuple[Tensor, Tensor]:
        """A prior's penalty ``[P]`` and its slope in the reward ``r``."""
        exact = self.mdp is not None
        w = 1.0 / (r.shape[-1] * r.shape[-2]) if exact else self.row_weight
        if kind == "l1":
            return self._mean(r.abs()), torch.sign(r) * w
        if kind == "l2":
            return self._mean(r.pow(2)), 2.0 * r * w
        # state_only: |D| with D = r - (the mean of r over the state's actions / rows)
        if exact:
            dev = r - r.mean(-1, keepdim=True)
            sign = torch.sign(dev)
            return self._mean(dev.abs()), (sign - sign.mean(-1, keepdim=True)) * w
        dev = r - self._group_mean(r)
        sign = torch.sign(dev) * self.row_weight
        group = torch.zeros_like(self.group_size).scatter_add(1, self.row_state, sign)
        back = (group / self.group_size).gather(1, self.row_state)
        return self._mean(dev.abs()), sign - back

    # ------------------------------------------------------------------ SCIRL
    def _setup_scirl(self) -> None:
        """Each problem's distinct expert pairs ``(s, a_E)``, with ``mu_E(s, a_E)`` and their
        share of D_E (LSTD-mu's ``mu_E`` is a function of the pair, so equal pairs give equal
        rows of the large-margin term), padded to one width."""
        runs = self.runs
        scores = [r.score for r in runs if isinstance(r.score, SCIRLScore)]
        assert len(scores) == len(runs)
        k = int(scores[0].theta.shape[0])
        p, n_a = len(runs), self.n_actions
        rows = []
        for trainer, run in zip(self.trainers, runs, strict=True):
            e = run.batch.expert
            mu_expert = trainer.mu_expert  # type: ignore[attr-defined]  # [N, k]
            flat = e.states.long() * n_a + e.actions.long()
            pairs, first, counts = _first_of_each(flat)
            rows.append((pairs % n_a, mu_expert[first], counts / len(flat)))
        width = max(len(r[0]) for r in rows)
        self.theta = torch.zeros(p, k, dtype=torch.float64, device=self.device)
        self.mu = torch.zeros(p, width, k, dtype=torch.float64, device=self.device)
        self.row_weight = torch.zeros(p, width, 1, dtype=torch.float64, device=self.device)
        actions = torch.zeros(p, width, dtype=torch.long, device=self.device)
        for i, (score, (a_e, mu, weight)) in enumerate(zip(scores, rows, strict=True)):
            m = len(a_e)
            self.mu[i, :m], self.row_weight[i, :m, 0], actions[i, :m] = mu, weight, a_e
            self.theta[i] = score.theta.detach()
        # the classifier's features are gamma mu_E(s_i, a_i) off the expert's action and
        # mu_E(s_i, a_i) on it: Q_theta(s_i, a) = (theta^T mu_E(s_i, a_i)) x that factor
        self.on_expert = torch.nn.functional.one_hot(actions, n_a).to(torch.float64)
        self.factor = torch.where(self.on_expert > 0, 1.0, self.gamma).to(torch.float64)
        self.lifts = self.margins[actions]  # [P, N, A]: l(a_i, b)

    def _scirl_objective(self, theta: Tensor) -> Tensor:
        m = torch.einsum("pnk,pk->pn", self.mu, theta).unsqueeze(-1)  # [P, N, 1]
        q = m * self.factor  # [P, N, A]
        lifted = (q + self.lifts).amax(-1, keepdim=True)
        chosen = (q * self.on_expert).sum(-1, keepdim=True)
        return ((lifted - chosen) * self.row_weight).sum((-2, -1))

    def _scirl_step(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """The objective ``[P]`` and its subgradient in ``theta``, written out."""
        m = torch.bmm(self.mu, theta.unsqueeze(-1))  # [P, N, 1]
        q = m * self.factor  # [P, N, A]
        lifted_all = q + self.lifts
        lifted = lifted_all.amax(-1, keepdim=True)
        chosen = (q * self.on_expert).sum(-1, keepdim=True)
        total = ((lifted - chosen) * self.row_weight).sum((-2, -1))
        g_q = (_tie_split(lifted_all, lifted, keepdim=True) - self.on_expert) * self.row_weight
        g_m = (g_q * self.factor).sum(-1, keepdim=True)  # [P, N, 1]
        return total, torch.bmm(g_m.transpose(1, 2), self.mu).squeeze(1)

    # ------------------------------------------------------------------ the loop
    def objective(self, theta: Tensor) -> Tensor:
        """The objective ``[P]`` through autograd (the reference of the written-out steps)."""
        return self._scirl_objective(theta) if self.scirl else self._linear_objective(theta)

    def step(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """``(objective [P], subgradient)`` at ``theta``, without autograd."""
        return self._scirl_step(theta) if self.scirl else self._linear_step(theta)

    def run(self) -> None:
        theta = self.theta.detach()
        p = theta.shape[0]
        dims = tuple(range(1, theta.dim()))
        expand = (p,) + (1,) * (theta.dim() - 1)
        best_loss = torch.full((p,), math.inf, dtype=torch.float64, device=self.device)
        best = theta.clone()
        for t in range(self.steps + 1):
            # the iterate after the last step is scored too; its subgradient is not used
            total, grad = self.step(theta)
            if not bool(torch.isfinite(total).all()):
                bad = int((~torch.isfinite(total)).nonzero()[0])
                raise FloatingPointError(
                    f"{self.trainers[bad].name}: the objective became {float(total[bad])} at "
                    f"step {t} (problem {bad} of fit_many); lower the learning rate or the "
                    "constraint weights"
                )
            improves = ~torch.isfinite(best_loss) | (
                total < best_loss - 1e-12 * best_loss.abs().clamp_min(1.0)
            )
            best_loss = torch.where(improves, total, best_loss)
            best = torch.where(improves.reshape(expand), theta, best)
            if t == self.steps:
                break
            # the normalised subgradient, each problem with its own norm
            norm = grad.pow(2).sum(dims).sqrt()
            alpha = self.scale / (t + 1)
            step = torch.where(norm > 0, alpha / norm.clamp_min(1e-300), torch.zeros_like(norm))
            theta = theta - step.reshape(expand) * grad
        with torch.no_grad():
            for i, run in enumerate(self.runs):
                assert run.score is not None
                run.score.theta.copy_(best[i])  # type: ignore[operator]
