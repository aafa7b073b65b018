"""The trainer base classes: one fit, many small algorithms (template method), as SB3 splits
``BaseAlgorithm`` from its on- and off-policy loops.

:class:`Trainer` owns seeding, the device, evaluation, timing and metrics; an algorithm without
an optimiser (Tree, CSI, Proj, MWAL, MMP) overrides :meth:`Trainer.build_score` and
:meth:`Trainer.finish`. :class:`GradientTrainer` adds the torch loop: the optimiser, logging, the
progress bar, early stopping and keeping the best iterate. A gradient learner overrides at most
three hooks:

- :meth:`GradientTrainer.build_score` -- the score function to optimise (or a fitted
  nonparametric one);
- :meth:`GradientTrainer.data_loss` -- the data term, e.g. the large-margin loss on D_CE;
- :meth:`Trainer.finish` -- what to make of the final score function (a reward, for IRL).

Reward constraints (:mod:`lfd_torch.trainers.constraints`) are added to the data term with their
weights.
An algorithm sees a :class:`~lfd_torch.mdp.TabularMDP` (or ``None`` when the dynamics are unknown)
and :class:`~lfd_torch.data.Transitions`, never a Garnet.
"""

from __future__ import annotations

import copy
import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Literal, TypedDict

if TYPE_CHECKING:  # annotations only (3.11's typing has them; 3.10 is supported)
    from typing_extensions import Unpack

import numpy as np
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from lfd_torch.data import Batch
from lfd_torch.logging import RunLogger
from lfd_torch.losses import expected_accuracy
from lfd_torch.mdp import TabularMDP
from lfd_torch.scores import ScoreFunction, greedy_policy_of_score

if TYPE_CHECKING:
    from lfd_torch.trainers.constraints import RewardConstraint

__all__ = [
    "Batch",
    "FitResult",
    "GradientTrainer",
    "NormalizedSubgradient",
    "Trainer",
    "default_lr",
    "optim_defaults",
    "LINEAR_DEFAULTS",
    "NEURAL_DEFAULTS",
    "seed_everything",
]

OptimizerName = Literal["subgradient", "adam"]

ConstraintWeight = float | Callable[[int], float]
"""A constraint's weight: a number, or a schedule ``weight(step) -> float``."""


def seed_everything(seed: int) -> torch.Generator:
    """The one seeding helper: seeds torch's global RNG and returns a dedicated generator."""
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


DEFAULT_LR = {"subgradient": 3.0, "adam": 1e-2}


def default_lr(optimizer: str) -> float:
    """The ``lr`` a trainer uses when given None: the normalised subgradient's step scale (the
    authors' schedule) or Adam's learning rate."""
    if optimizer not in DEFAULT_LR:
        raise ValueError(f"optimizer must be one of {sorted(DEFAULT_LR)}, got {optimizer!r}")
    return DEFAULT_LR[optimizer]


@dataclass(frozen=True)
class OptimDefaults:
    """What a trainer uses for the options it is not given, chosen by its score function."""

    optimizer: OptimizerName
    steps: int
    weight_decay: float = 0.0


LINEAR_DEFAULTS = OptimDefaults("subgradient", 300)
"""Linear scores (and every non-neural one): the authors' normalised subgradient, 300 steps,
which reproduces the paper's numbers."""

NEURAL_DEFAULTS = OptimDefaults("adam", 300, weight_decay=1.0)
"""MLP Q-networks: Adam (lr 1e-2; RCAL's own steps after its warm start 1e-3,
:meth:`~lfd_torch.trainers.RCALTrainer.loop_lr`) with decoupled weight decay 1.0 (AdamW), 300
full-batch steps. Chosen on the control-task benchmark (docs/control.md): without weight decay
MLP RCAL from one CartPole episode reached a normalised score of 0.73, with it 0.97 (both with
RCAL's own steps at 1e-2, ``--rcal-lr 0.01``)."""


def optim_defaults(score: nn.Module | None) -> OptimDefaults:
    """:data:`NEURAL_DEFAULTS` for an :class:`~lfd_torch.scores.MLPScore`, else
    :data:`LINEAR_DEFAULTS`."""
    from lfd_torch.scores import MLPScore

    return NEURAL_DEFAULTS if isinstance(score, MLPScore) else LINEAR_DEFAULTS


@dataclass
class FitResult:
    """A trained learner: its score function, the greedy policy ``[S, A]`` (tabular problems),
    the reward it implies or learned ``[S, A]`` (IRL algorithms), final metrics and the history
    of logged values."""

    score: nn.Module | None
    policy: Tensor | None
    reward: Tensor | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    history: list[dict[str, float]] = field(default_factory=list)
    # metrics of ``policy`` are named ``T{policy_suffix}``: "" for IL, "_policy" for the greedy
    # policy of an IRL score function, "_mixture_stationary" for the state-wise average of the
    # Proj / MWAL iterates, "_solver" for MMP's last solve (for IRL, T is the reward's)
    policy_suffix: str = ""
    # a reward as a module, where there is no [S, A] table: CSI's regression head on vector
    # observations (a :class:`~lfd_torch.rewards.RewardNetwork`)
    reward_model: nn.Module | None = None


class NormalizedSubgradient(torch.optim.Optimizer):
    """The authors' optimiser (SPEC section 7): ``theta <- theta - alpha_t g / ||g||`` with
    ``alpha_t = scale / (t + 1)``; ``||g||`` is the norm over all parameters together."""

    def __init__(self, params: Iterable[Tensor], *, scale: float = 3.0) -> None:
        if scale <= 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        super().__init__(params, {"scale": scale})
        self.t = 0

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> None:  # type: ignore[override]
        grads = [p.grad for g in self.param_groups for p in g["params"] if p.grad is not None]
        norm: Tensor | float = 0.0
        if grads:  # the squares summed one parameter after another (as sum() would)
            total = (grads[0].double() ** 2).sum()
            for gr in grads[1:]:
                total = total + (gr.double() ** 2).sum()
            norm = torch.sqrt(total)
        if float(norm) > 0:
            for group in self.param_groups:
                alpha = group["scale"] / (self.t + 1)
                for p in group["params"]:
                    if p.grad is not None:
                        p.add_(p.grad, alpha=-alpha / float(norm))
        self.t += 1


class TrainerOptions(TypedDict, total=False):
    """The options every trainer takes (:class:`Trainer`); a subclass passes them on as
    ``**kwargs: Unpack[TrainerOptions]``."""

    seed: int
    device: torch.device | str
    logger: RunLogger | None
    progress: bool | None


class LoopOptions(TrainerOptions, total=False):
    """:class:`GradientTrainer`'s loop options besides its constraints (each subclass states
    the constraints it adds), with :class:`TrainerOptions`."""

    score: ScoreFunction | None
    steps: int | None
    optimizer: OptimizerName | None
    lr: float | None
    weight_decay: float | None
    batch_size: int | None
    margin: float
    patience: int | None
    eval_every: int
    log_every: int


class BoostOptions(TrainerOptions, total=False):
    """Boosted RCAL's loop options (it sets its own score, steps and optimisation), with
    :class:`TrainerOptions`."""

    batch_size: int | None
    margin: float
    patience: int | None
    eval_every: int
    log_every: int


class Trainer:
    """Base class of every learner. Keyword-only configuration; call :meth:`fit`.

    It owns seeding, the device, the evaluation callback, timing and the final metrics; an
    algorithm builds its output in :meth:`build_score` and :meth:`finish`. Learners that train
    a score function by gradient steps derive from :class:`GradientTrainer`, which adds the
    torch loop; the others (Tree, CSI, Proj, MWAL, MMP) have no optimiser and no steps.

    Args:
        seed: seeds torch (and the algorithm's own generators).
        device: where tensors live; the model, data and MDP are moved there.
        logger: a :class:`~lfd_torch.logging.RunLogger` (TensorBoard) or None.
        progress: tqdm bar; None shows it only on a TTY.
    """

    name: ClassVar[str] = "trainer"

    def __init__(
        self,
        *,
        seed: int = 0,
        device: torch.device | str = "cpu",
        logger: RunLogger | None = None,
        progress: bool | None = None,
    ) -> None:
        self.seed = seed
        self.device = torch.device(device)
        self.logger = logger or RunLogger(None)
        self.progress = progress
        self.generator = torch.Generator()
        self.log_offset = 0

    def options(self) -> dict[str, Any]:
        """The base class's options, for building a related trainer with :meth:`clone`."""
        return {
            "seed": self.seed,
            "device": self.device,
            "logger": self.logger,
            "progress": self.progress,
        }

    def clone(self, cls: type[Trainer] | None = None, **changes: Any) -> Trainer:
        """A trainer of class ``cls`` (default: this one's) with this trainer's options, some
        changed: RCAL's Classif warm start is ``self.clone(ClassifTrainer, steps=...,
        constraints=())``. A class with options of its own takes them in ``changes``."""
        return (cls or type(self))(**{**self.options(), **changes})

    # ------------------------------------------------------------------ hooks
    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module | None:
        """Hook 1: the fitted score function, or None when the algorithm works in
        :meth:`finish` (an IRL algorithm that solves MDPs). Default: None."""
        return None

    def gradient_steps(self) -> int:
        """The steps of a torch loop after :meth:`build_score`: none here
        (:class:`GradientTrainer` has one)."""
        return 0

    def finish(self, score: nn.Module | None, batch: Batch, mdp: TabularMDP | None) -> FitResult:
        """Hook 2: the result. Default: the score function and its greedy policy."""
        assert score is not None, "the default finish needs a score function"
        policy = greedy_policy_of_score(score, batch.n_states) if batch.n_states else None
        return FitResult(score=score, policy=policy)

    # ------------------------------------------------------------------ fit
    def fit(
        self,
        batch: Batch,
        *,
        mdp: TabularMDP | None = None,
        evaluate: Callable[[Tensor], dict[str, float]] | None = None,
    ) -> FitResult:
        """Train on ``batch``; ``mdp`` is the model when the dynamics are known (else None).

        ``evaluate(policy) -> {"T": ...}`` scores a greedy policy on the true model (logged as
        ``eval/...``); the learner never sees what it uses. A :class:`GradientTrainer` keeps the
        iterate of the smallest objective (the authors keep the smallest subgradient norm; the
        best objective reaches a loss at least as low, which is what SPEC section 7 asks of an
        optimiser).
        """
        run = self._begin(batch, mdp, evaluate)
        if run.optimises:
            self._loop(run)
        return self._end(run)

    def _loop(self, run: _Run) -> None:
        """The torch loop of one fit: none here (:class:`GradientTrainer` has one)."""

    def _begin(
        self,
        batch: Batch,
        mdp: TabularMDP | None,
        evaluate: Callable[[Tensor], dict[str, float]] | None,
    ) -> _Run:
        """:meth:`fit` up to the torch loop: seeding, device, :meth:`build_score`. Shared with
        :func:`lfd_torch.trainers.batched.fit_many`, which runs the loop of many fits as one
        program between this and :meth:`_end`."""
        start = time.perf_counter()
        evaluate = self._timed(evaluate)
        self.generator = seed_everything(self.seed)
        self.log_offset = 0  # build_score may move it (a warm start logs its own steps first)
        batch = batch.to(self.device)
        mdp = None if mdp is None else mdp.to(self.device)
        score = self.build_score(batch, mdp)
        params: list[Tensor] = []
        if score is not None:
            score = score.to(self.device)
            params = [p for p in score.parameters() if p.requires_grad]
        run = _Run(batch, mdp, score, params, evaluate)
        run.optimises = score is not None and bool(params) and self.gradient_steps() > 0
        run.own_seconds = time.perf_counter() - start
        return run

    def _end(self, run: _Run, finished: FitResult | None = None) -> FitResult:
        """:meth:`fit` after the torch loop: :meth:`finish` (or its result ``finished``, made
        by :func:`lfd_torch.trainers.batched.fit_many` beside other fits), the metrics, the
        final evaluation and the learner's seconds."""
        start = time.perf_counter()
        batch, mdp, score, evaluate = run.batch, run.mdp, run.score, run.evaluate
        result = self.finish(score, batch, mdp) if finished is None else finished
        result.history = run.history + result.history
        if result.score is not None:
            with torch.no_grad():
                scores = result.score(batch.expert.states)
            result.metrics["train_accuracy"] = expected_accuracy(scores, batch.expert.actions)
        if evaluate is not None and result.policy is not None:
            final = {f"{k}{result.policy_suffix}": v for k, v in evaluate(result.policy).items()}
            result.metrics.update(final)
            self.logger.scalars(
                {f"eval/{k}": v for k, v in final.items()},
                self.log_offset + self.gradient_steps(),
            )
        # the learner's time: the evaluations on the true model are not part of it; a fit of
        # fit_many counts its share of the batched loop
        own = run.own_seconds + time.perf_counter() - start
        result.metrics["seconds"] = own + run.shared_seconds - self._eval_seconds
        return result

    def _timed(
        self, evaluate: Callable[[Tensor], dict[str, float]] | None
    ) -> Callable[[Tensor], dict[str, float]] | None:
        self._eval_seconds = 0.0
        if evaluate is None:
            return None

        def timed(policy: Tensor) -> dict[str, float]:
            t0 = time.perf_counter()
            try:
                return evaluate(policy)
            finally:
                self._eval_seconds += time.perf_counter() - t0

        return timed


class GradientTrainer(Trainer):
    """A learner whose score function is trained by gradient steps: the torch loop, the
    optimiser, logging, the progress bar, early stopping and the best iterate. An algorithm
    overrides at most :meth:`build_score`, :meth:`data_loss` and :meth:`finish`.

    Args:
        score: the score function to train (a :class:`~lfd_torch.scores.ScoreFunction`); an
            algorithm may build its own in :meth:`build_score` instead.
        constraints: ``(constraint, weight)`` pairs added to the data term.
        steps: optimisation steps (default by score function, :func:`optim_defaults`: 300).
        optimizer: ``subgradient`` (the authors' normalised schedule; ``lr`` scales it, default
            3) or ``adam`` (``lr`` default 1e-2). Default by score function: ``adam`` for an
            MLP Q-network, ``subgradient`` otherwise.
        batch_size: minibatch size: each step draws this many expert pairs and this many D_R
            transitions with replacement (:meth:`Batch.sample`). None: full batch. With
            minibatches the last iterate is kept (a minibatch objective cannot rank iterates).
        weight_decay: Adam's decoupled weight decay (AdamW); default by score function (see
            :data:`NEURAL_DEFAULTS`); the subgradient optimiser takes none.
        margin: the large-margin ``l`` (SPEC: 1).
        patience: stop when the objective has not improved for this many steps (off: None).
        eval_every: call the ``evaluate`` callback every this many steps when the logger
            writes (the scores are only logged), and at the end in every case.
        log_every: log the losses every this many steps.
        **kwargs: the :class:`Trainer` options (seed, device, logger, progress).
    """

    name: ClassVar[str] = "gradient-trainer"

    def __init__(
        self,
        *,
        score: ScoreFunction | None = None,
        constraints: Sequence[tuple[RewardConstraint, ConstraintWeight]] = (),
        steps: int | None = None,
        optimizer: OptimizerName | None = None,
        lr: float | None = None,
        weight_decay: float | None = None,
        batch_size: int | None = None,
        margin: float = 1.0,
        patience: int | None = None,
        eval_every: int = 50,
        log_every: int = 10,
        **kwargs: Unpack[TrainerOptions],
    ) -> None:
        super().__init__(**kwargs)
        defaults = optim_defaults(score)
        steps = defaults.steps if steps is None else steps
        optimizer = defaults.optimizer if optimizer is None else optimizer
        if weight_decay is None:
            weight_decay = defaults.weight_decay if optimizer == "adam" else 0.0
        if not (math.isfinite(weight_decay) and weight_decay >= 0):
            raise ValueError(f"weight_decay must be finite and >= 0, got {weight_decay}")
        if weight_decay > 0 and optimizer != "adam":
            raise ValueError("weight_decay needs optimizer='adam' (the subgradient takes none)")
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        if optimizer not in ("subgradient", "adam"):
            raise ValueError(f"optimizer must be 'subgradient' or 'adam', got {optimizer!r}")
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 (or None: full batch), got {batch_size}")
        if batch_size is not None and patience is not None:
            raise ValueError(
                "patience needs full-batch training (a minibatch objective cannot tell whether "
                "an iterate improved); pass batch_size=None or patience=None"
            )
        for item in constraints:
            if not (isinstance(item, tuple) and len(item) == 2):
                raise TypeError("constraints must be (RewardConstraint, weight) pairs")
            if not (callable(item[1]) or isinstance(item[1], int | float)):
                raise TypeError(
                    "a constraint's weight is a number or a schedule weight(step) -> float, "
                    f"got {type(item[1]).__name__}"
                )
        self.score = score
        self.constraints = list(constraints)
        self.steps = steps
        self.optimizer: OptimizerName = optimizer
        self.lr = lr
        self.weight_decay = weight_decay
        self.batch_size = batch_size
        self.margin = margin
        self.patience = patience
        self.eval_every = eval_every
        self.log_every = log_every

    def options(self) -> dict[str, Any]:
        """The base class's options as this trainer resolved them (the optimiser and steps
        its score function chose), for building a related trainer with :meth:`clone`."""
        return {
            **super().options(),
            "score": self.score,
            "constraints": list(self.constraints),
            "steps": self.steps,
            "optimizer": self.optimizer,
            "lr": self.lr,
            "weight_decay": self.weight_decay,
            "batch_size": self.batch_size,
            "margin": self.margin,
            "patience": self.patience,
            "eval_every": self.eval_every,
            "log_every": self.log_every,
        }

    # ------------------------------------------------------------------ hooks
    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module | None:
        """Hook 1: the score function to optimise (None: nothing to optimise, e.g. an IRL
        algorithm that works in :meth:`finish`). Default: a copy of the ``score`` given at init,
        so that every fit starts from the same initial parameters (fitting twice gives the same
        result; the trained copy is the result's ``score``)."""
        if self.score is None:
            raise ValueError(f"{type(self).__name__} needs a score function: pass score=...")
        return copy.deepcopy(self.score)

    def gradient_steps(self) -> int:
        """The steps of the torch loop (``steps``); a trainer that optimises in
        :meth:`build_score` instead (boosting) returns 0."""
        return self.steps

    def data_loss(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        """Hook 2: the data term of the objective (logged as ``loss/margin``); the result is
        :meth:`Trainer.finish`'s (hook 3)."""
        raise NotImplementedError(f"{type(self).__name__} must implement data_loss")

    # ------------------------------------------------------------------ the loop
    def objective(
        self, score: nn.Module, batch: Batch, mdp: TabularMDP | None, step: int = 0
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(total, data term, weighted constraints)`` at optimisation step ``step``; each
        constraint's weighted penalty is kept in ``self.penalties`` (logged as
        ``loss/constraint/{name}``). A weight may be a schedule, ``weight(step) -> float``
        (imitation's ``lambda_updater`` habit)."""
        data = self.data_loss(score, batch, mdp)
        constraint = torch.zeros((), dtype=data.dtype, device=data.device)
        self.penalties: dict[str, Tensor] = {}
        for name, (c, weight) in zip(self.constraint_names(), self.constraints, strict=True):
            w = constraint_weight(weight, step)
            if w != 0:
                term = w * c.penalty(score, batch, mdp).to(data.dtype)
                self.penalties[name] = term
                constraint = constraint + term
        return data + constraint, data, constraint

    def constraint_names(self) -> list[str]:
        """Each constraint's tag name: its ``name``, numbered when two share one."""
        names = [c.name for c, _ in self.constraints]
        return [n if names.count(n) == 1 else f"{n}_{i}" for i, n in enumerate(names)]

    def penalty_scalars(self) -> dict[str, float]:
        """``loss/constraint/{name}`` of the last :meth:`objective` call."""
        return {
            f"loss/constraint/{k}": float(v.detach())
            for k, v in getattr(self, "penalties", {}).items()
        }

    def loop_lr(self) -> float:
        """The step scale or learning rate of this trainer's torch loop: ``lr``, else the
        optimiser's default (:func:`default_lr`)."""
        return default_lr(self.optimizer) if self.lr is None else self.lr

    def _make_optimizer(self, params: list[Tensor]) -> torch.optim.Optimizer:
        lr = self.loop_lr()
        if self.optimizer == "adam":
            if self.weight_decay > 0:
                return torch.optim.AdamW(params, lr=lr, weight_decay=self.weight_decay)
            return torch.optim.Adam(params, lr=lr)
        return NormalizedSubgradient(params, scale=lr)

    def _loop(self, run: _Run) -> None:
        """The torch loop of one fit (:meth:`_optimise`), its seconds kept on ``run``."""
        t0 = time.perf_counter()
        assert run.score is not None
        self._optimise(
            run.score, run.params, run.batch, run.mdp, run.evaluate, run.history, self.log_offset
        )
        run.shared_seconds = time.perf_counter() - t0

    def _optimise(
        self,
        score: nn.Module,
        params: list[Tensor],
        batch: Batch,
        mdp: TabularMDP | None,
        evaluate: Callable[[Tensor], dict[str, float]] | None,
        history: list[dict[str, float]],
        step_offset: int,
    ) -> None:
        opt = self._make_optimizer(params)
        best_loss, best_state, since_best = math.inf, _snapshot(score), 0
        show = self.progress if self.progress is not None else sys.stderr.isatty()
        n_steps = self.gradient_steps()
        bar = tqdm(range(n_steps), desc=self.name, disable=not show, leave=False)
        minibatches = self.batch_size is not None
        for t in bar:
            opt.zero_grad(set_to_none=True)
            step_batch = (
                batch.sample(self.batch_size, self.generator)
                if self.batch_size is not None
                else batch
            )
            total, data, constraint = self.objective(score, step_batch, mdp, step_offset + t)
            if not torch.isfinite(total):
                raise FloatingPointError(
                    f"{self.name}: the objective became {total.item()} at step {t}; "
                    "lower the learning rate or the constraint weights"
                )
            total.backward()
            value = total.item()
            # the objective at the current iterate is known before the step: keep the best
            if not minibatches:  # with minibatches the last iterate is kept
                if _improves(value, best_loss):
                    best_loss, best_state, since_best = value, _snapshot(score), 0
                else:
                    since_best += 1
            if t % self.log_every == 0 or t == n_steps - 1:
                grad_norm = math.sqrt(
                    sum(float((p.grad.double() ** 2).sum()) for p in params if p.grad is not None)
                )
                row = {
                    "step": float(step_offset + t),
                    "loss/total": value,
                    "loss/margin": data.item(),
                    "loss/constraint": constraint.item(),
                    **self.penalty_scalars(),
                    "train/grad_norm": grad_norm,
                }
                if batch.n_states:
                    with torch.no_grad():
                        row["train/expert_accuracy"] = expected_accuracy(
                            score(batch.expert.states), batch.expert.actions
                        )
                history.append(row)
                self.logger.scalars({k: v for k, v in row.items() if k != "step"}, step_offset + t)
                bar.set_postfix(loss=f"{value:.4f}")
            # mid-training scores only go to TensorBoard: without a log they are not computed
            # (an evaluation of a d=3 Garnet costs as much as a few dozen steps)
            if (
                evaluate is not None
                and self.logger.enabled
                and batch.n_states
                and t % self.eval_every == 0
                and t > 0
            ):
                metrics = evaluate(greedy_policy_of_score(score, batch.n_states))
                self.logger.scalars({f"eval/{k}": v for k, v in metrics.items()}, step_offset + t)
            if self.patience is not None and since_best >= self.patience:
                break
            opt.step()
        else:
            # the iterate after the last step has not been scored yet
            if not minibatches:
                with torch.no_grad():
                    value = self.objective(score, batch, mdp, step_offset + n_steps)[0].item()
                if _improves(value, best_loss):
                    best_loss, best_state = value, _snapshot(score)
        bar.close()
        if not minibatches:
            score.load_state_dict(best_state)


@dataclass
class _Run:
    """One fit between :meth:`Trainer._begin` and :meth:`Trainer._end`."""

    batch: Batch
    mdp: TabularMDP | None
    score: nn.Module | None
    params: list[Tensor]
    evaluate: Callable[[Tensor], dict[str, float]] | None
    history: list[dict[str, float]] = field(default_factory=list)
    optimises: bool = False
    own_seconds: float = 0.0  # this fit's own work, evaluations included (they are subtracted)
    shared_seconds: float = 0.0  # the torch loop: its own, or its share of a batched one


def constraint_weight(weight: ConstraintWeight, step: int) -> float:
    """A constraint's weight at ``step``: the number, or the schedule's value (finite, >= 0)."""
    if not callable(weight):
        return weight
    value = float(weight(step))
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"a constraint's weight schedule gave {value} at step {step}")
    return value


def _snapshot(module: nn.Module) -> dict[str, Any]:
    """A copy of ``module``'s state (the best iterate), cheaper than ``deepcopy``; an extra
    state that is not a tensor (fitted trees) is deep-copied."""
    return {
        k: v.detach().clone() if isinstance(v, Tensor) else copy.deepcopy(v)
        for k, v in module.state_dict().items()
    }


def _improves(value: float, best: float) -> bool:
    """Strictly better than ``best`` beyond round-off (ties keep the earlier iterate)."""
    return not math.isfinite(best) or value < best - 1e-12 * max(1.0, abs(best))


def as_numpy(x: Tensor | np.ndarray | Any) -> np.ndarray:
    """Detach a tensor to a CPU numpy array (for sklearn)."""
    return x.detach().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x)
