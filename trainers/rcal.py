"""RCAL: Residual Classification for Apprenticeship Learning (paper, Section IV-C).

``min_Q L(Q) + lambda ||J*Q||_{1, nu}``: large margin plus an L1 penalty on the reward the score
function implies (Theorem 2), which uses the dynamics to prefer score functions that are optimal
Q-functions of sparse rewards. With the model the penalty is the exact ``mean |J*Q|``; without it
the sampled proxy over D_R (both in :class:`~lfd_torch.trainers.constraints.L1Sparsity`). The
criterion is not convex, so RCAL starts from the Classif solution (Section IV-C).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only (3.11's typing has them; 3.10 is supported)
    from typing_extensions import Unpack

import numpy as np
import torch
from torch import Tensor, nn

from lfd_torch.features import StateFeatures
from lfd_torch.mdp import TabularMDP
from lfd_torch.scores import BoostedScore, ScoreFunction
from lfd_torch.trainers.base import (
    Batch,
    BoostOptions,
    ConstraintWeight,
    FitResult,
    GradientTrainer,
    LoopOptions,
    _improves,
    constraint_weight,
)
from lfd_torch.trainers.classif import ClassifTrainer
from lfd_torch.trainers.constraints import L1Sparsity, RewardConstraint, StateOnlyReward
from lfd_torch.trees import RegressionTreeFitter, predict_tree

__all__ = ["RCALTrainer", "BoostedRCALTrainer"]


FINETUNE_LR_DIVISOR = 10
"""RCAL's own Adam steps take the warm start's learning rate divided by this when not given
one (:meth:`RCALTrainer.loop_lr`)."""


class RCALTrainer(ClassifTrainer):
    """Large margin + ``lam`` * L1 sparsity of ``J*Q``, warm-started from Classif.

    Args:
        lam: RCAL's lambda (paper: 0.1).
        classif_steps: steps of the Classif warm start (default: ``steps``).
        extra_constraints: further ``(constraint, weight)`` pairs, e.g. a user's own.
        warm_start: a Classif fit on the same data with the same settings (e.g. the Classif run
            of the same sweep unit): its score function is copied and the warm start is not
            rerun (this fit's ``seconds`` then leave it out).
        finetune_lr: Adam's learning rate for RCAL's own steps, after the warm start (default:
            a tenth of ``lr``, see :meth:`loop_lr`). The normalised subgradient (the authors'
            optimiser) takes ``lr`` in both phases and refuses this option.
        **kwargs: the :class:`~lfd_torch.trainers.base.Trainer` options.

    With ``lam = 0`` and no extra constraint, RCAL's criterion is Classif's: the Classif solution
    it starts from is returned unchanged.
    """

    name = "rcal"

    def __init__(
        self,
        *,
        lam: float = 0.1,
        classif_steps: int | None = None,
        extra_constraints: Sequence[tuple[RewardConstraint, ConstraintWeight]] = (),
        warm_start: FitResult | None = None,
        finetune_lr: float | None = None,
        **kwargs: Unpack[LoopOptions],
    ) -> None:
        if lam < 0:
            raise ValueError(f"lam must be >= 0, got {lam}")
        if finetune_lr is not None and not (math.isfinite(finetune_lr) and finetune_lr > 0):
            raise ValueError(f"finetune_lr must be a finite number > 0, got {finetune_lr}")
        if warm_start is not None and warm_start.score is None:
            raise ValueError("warm_start must be a fitted result with a score function")
        self.warm_start = warm_start
        constraints = [(L1Sparsity(), lam), *extra_constraints]
        super().__init__(constraints=constraints, **kwargs)
        self.lam = lam
        if finetune_lr is not None and self.optimizer != "adam":
            raise ValueError(
                f"finetune_lr is Adam's; the {self.optimizer} optimiser takes lr in both phases"
            )
        self.finetune_lr = finetune_lr
        self.classif_steps = self.steps if classif_steps is None else classif_steps
        if all(not callable(w) and w == 0 for _, w in self.constraints):
            self.steps = 0  # the criterion is Classif's: its solution is RCAL's

    def loop_lr(self) -> float:
        """The learning rate of RCAL's own steps (the warm start, a Classif trainer, has its
        own: ``lr``). With Adam, ``finetune_lr``, else a tenth of ``lr``: a fresh Adam starts
        every weight moving by about ``lr`` a step whatever its gradient, which throws a
        converged warm start far off (from one CartPole episode the objective rose from 0.359
        to 0.42 in 10 steps at 1e-2, and the best iterate kept was the warm start itself; at
        1e-3 it fell to 0.333). With the normalised subgradient, ``lr`` (its step scale
        decays as the authors' schedule says)."""
        lr = super().loop_lr()
        if self.optimizer != "adam":
            return lr
        return lr / FINETUNE_LR_DIVISOR if self.finetune_lr is None else self.finetune_lr

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module:
        self.log_offset = self.classif_steps  # RCAL's own steps follow Classif's in TensorBoard
        if self.warm_start is not None:
            warm_score = self.warm_start.score
            assert warm_score is not None  # checked in __init__
            return copy.deepcopy(warm_score)
        # the clone starts from the score given at init (its own fit copies it)
        warm = self.clone(ClassifTrainer, steps=self.classif_steps, constraints=())
        score = warm.fit(batch, mdp=mdp).score
        assert score is not None
        return score


class _PointScore(ScoreFunction):
    """Scores looked up in a ``[P, A]`` table over a fixed set of states (the boosting points),
    so the RCAL criterion and every constraint can be differentiated point by point."""

    def __init__(self, values: Tensor, position: Tensor) -> None:
        super().__init__()
        self.values, self.position, self.n_actions = values, position, values.shape[1]

    def forward(self, states: Tensor) -> Tensor:
        return self.values[self.position[states]]

    def table(self, n_states: int) -> Tensor:
        return self.values[self.position[:n_states]]


class _Criterion:
    """Boosted RCAL's criterion at the point table ``q`` (``[P, A]``) and its gradient, by hand.

    For the trainer's own criterion only (see :meth:`BoostedRCALTrainer._hand_gradient`):
    Classif's large margin on D_CE plus ``w * L1Sparsity`` (exact ``mean |J*Q|`` with the model,
    the sampled proxy over D_R without), and with ``state_only`` a second term ``w2 *
    StateOnlyReward`` (exact ``mean |J*Q - mean_b J*Q|``, or its sampled form over the
    transitions of D_R that share a state). The forward runs the torch operations of
    :func:`~lfd_torch.losses.large_margin`, :func:`~lfd_torch.losses.implied_reward` and the
    penalties, and the gradient the operations autograd's backward of them runs, in the order it
    runs them (the ``1/n`` of each mean, ``sgn`` for ``|.|``, the even split of ``amax``'s
    gradient among tied maxima, index accumulation in row order, the contributions to ``q``
    summed in the engine's order: the later-built nodes first): the same numbers, bit for bit,
    as ``torch.autograd.grad`` (``tests/trainers/test_boost_fast.py`` checks it), without
    building a graph each round.
    """

    def __init__(
        self,
        position: Tensor,
        batch: Batch,
        mdp: TabularMDP | None,
        margin: float,
        state_only: bool = False,
    ) -> None:
        from lfd_torch.losses import margin_matrix

        expert, d_r = batch.expert, batch.transitions
        self.n_points, self.n_actions = int(position.max()) + 1, batch.n_actions
        self.rows = position[expert.states]
        self.act = expert.actions.long().unsqueeze(-1)
        self.n_rows = self.rows.shape[0]
        if self.n_rows == 0:
            raise ValueError("the large-margin loss needs at least one expert sample")
        self.l_mat = margin_matrix(expert.actions, batch.n_actions, margin).to(torch.float64)
        self.flat_rows = self._flat(self.rows)
        self.mdp = mdp
        self.state_only = state_only
        if mdp is not None:
            self.table_rows = position[: mdp.n_states]
            # all states are points, in order: q[table_rows] is q, and accumulating into zeros
            # along it is adding 0.0 (which turns -0.0 into 0.0)
            self.identity = torch.equal(self.table_rows, torch.arange(self.n_points))
            self.next_states = mdp.next_states.reshape(-1)
            self.probs = mdp.probs.to(torch.float64)
            self.gamma_sa = mdp._gamma_sa(self.l_mat)
        else:
            self.rows_s = position[d_r.states]
            self.rows_n = position[d_r.next_states]
            self.flat_s, self.flat_n = self._flat(self.rows_s), self._flat(self.rows_n)
            self.act_r = d_r.actions.unsqueeze(-1)
            self.terminated = d_r.terminated
            self.gamma = batch.gamma
            if state_only:  # StateOnlyReward's groups: the transitions of each state of D_R
                self.group = d_r.states
                self.n_groups = int(d_r.states.max()) + 1
                ones = torch.ones(len(d_r.states), dtype=torch.float64)
                self.count = torch.zeros(self.n_groups, dtype=torch.float64).index_add(
                    0, self.group, ones
                )

    def _flat(self, rows: Tensor) -> Tensor:
        """The flat ``[P * A]`` index of each entry of ``q[rows]``, row by row."""
        return (rows.unsqueeze(-1) * self.n_actions + torch.arange(self.n_actions)).reshape(-1)

    def _accumulate(self, flat: Tensor, grad: Tensor, size: int) -> Tensor:
        """``zeros.index_put_((rows,), grad, accumulate=True)``, autograd's backward of an index:
        the same sums in the same order (one entry after the other), as a weighted bincount."""
        return torch.bincount(flat, weights=grad.reshape(-1), minlength=size)

    def _reward(self, q: Tensor) -> tuple[Tensor, tuple[Tensor, ...]]:
        """``J*Q`` (exact ``[S, A]`` or sampled ``[N_R]``) and what its backward needs."""
        if self.mdp is not None:
            table = q if self.identity else q[self.table_rows]
            v = table.amax(-1)
            # j_star: table - gamma_sa * expect(v), expect = (v[..., ns] * probs).sum(-1)
            vi = v.take(self.next_states).reshape(self.probs.shape)
            return table - self.gamma_sa * (vi * self.probs).sum(-1), (table, v)
        s1 = q[self.rows_s]
        q_sa = s1.gather(-1, self.act_r).squeeze(-1)
        s2 = q[self.rows_n]
        nv_max = s2.amax(-1)
        nv = nv_max
        if self.terminated is not None:
            nv = torch.where(self.terminated, torch.zeros_like(nv_max), nv_max)
        return q_sa - self.gamma * nv, (s1, s2, nv_max)

    def _reward_backward(self, g_r: Tensor, saved: tuple[Tensor, ...], size: int) -> list[Tensor]:
        """The contributions of ``J*Q``'s backward (gradient ``g_r``) to ``q``, in the order
        the engine adds them."""
        g_sub = -g_r
        if self.mdp is not None:
            table, v = saved
            g_e = g_sub * self.gamma_sa
            g_vi = g_e.unsqueeze(-1).expand(self.probs.shape) * self.probs
            g_v = self._accumulate(self.next_states, g_vi, v.numel())
            mask_v = table == v.unsqueeze(-1)
            g_table = g_r + (g_v.unsqueeze(-1) / mask_v.sum(-1, keepdim=True)) * mask_v
            if self.identity:
                return [g_table + 0.0]
            grad = torch.zeros(size // self.n_actions, self.n_actions, dtype=g_table.dtype)
            return [grad.index_put_((self.table_rows,), g_table, accumulate=True)]
        s1, s2, nv_max = saved
        shape = (size // self.n_actions, self.n_actions)
        g_nv = g_sub * self.gamma
        if self.terminated is not None:
            g_nv = torch.where(self.terminated, torch.zeros((), dtype=g_nv.dtype), g_nv)
        mask_n = s2 == nv_max.unsqueeze(-1)
        g_s2 = (g_nv.unsqueeze(-1) / mask_n.sum(-1, keepdim=True)) * mask_n
        g_s1 = torch.zeros_like(s1).scatter_add_(-1, self.act_r, g_r.unsqueeze(-1))
        grad_n = self._accumulate(self.flat_n, g_s2, size).reshape(shape)
        grad_s = self._accumulate(self.flat_s, g_s1, size).reshape(shape)
        # the engine runs the later-built nodes first: s' rows, then s rows
        return [grad_n, grad_s]

    def _state_only(self, r: Tensor) -> tuple[Tensor, Tensor]:
        """StateOnlyReward's penalty at ``J*Q = r`` and the deviation it takes the mean of."""
        if self.mdp is not None:
            dev = r - r.mean(-1, keepdim=True)
        else:
            total = torch.zeros(self.n_groups, dtype=r.dtype).index_add(0, self.group, r)
            dev = r - (total / self.count)[self.group]
        return dev.abs().mean(), dev

    def _state_only_backward(self, g_pen: Tensor, dev: Tensor) -> Tensor:
        """The gradient of ``g_pen * penalty`` with respect to ``r``."""
        g_dev = (g_pen.expand(dev.shape) / dev.numel()) * dev.sgn()  # mean of |dev|
        if self.mdp is not None:
            # dev = r - mean_b r: the mean's backward spreads -sum_b g_dev evenly over b
            g_mean = (-g_dev).sum(-1, keepdim=True).expand(dev.shape) / dev.shape[-1]
            return g_dev + g_mean
        # dev = r - (total / count)[group], total = index_add(group, r)
        g_x = torch.zeros(self.n_groups, dtype=dev.dtype).index_put_(
            (self.group,), -g_dev, accumulate=True
        )
        return g_dev + (g_x / self.count).index_select(0, self.group)

    def __call__(
        self, q: Tensor, w: float, w2: float = 0.0
    ) -> tuple[Tensor, list[Tensor | None], Tensor, Tensor]:
        """``(data term, [weighted L1 term, weighted state-only term] (None where the weight
        is 0; the second only with state_only), total, gradient of total)``."""
        one = torch.ones((), dtype=torch.float64)  # autograd.grad's grad_outputs
        size = q.numel()
        # -- data term: large_margin(q[rows], actions, margin)
        scores = q[self.rows]
        chosen = scores.gather(-1, self.act).squeeze(-1)
        m = scores + self.l_mat
        mx = m.amax(-1)
        data = (mx - chosen).mean()
        weights = [w, w2] if self.state_only else [w]
        terms: list[Tensor | None] = [None] * len(weights)
        constraint = torch.zeros((), dtype=torch.float64)
        r: Tensor | None = None
        saved: tuple[Tensor, ...] = ()
        dev: Tensor | None = None
        if any(x != 0 for x in weights):
            r, saved = self._reward(q)
            if w != 0:
                term = w * r.abs().mean()
                terms[0], constraint = term, constraint + term
            if self.state_only and w2 != 0:
                pen, dev = self._state_only(r)
                term = w2 * pen
                terms[1], constraint = term, constraint + term
        total = data + constraint

        # -- the gradient of total (autograd's backward, by hand)
        g_d = one.expand(self.n_rows) / self.n_rows  # mean
        mask = m == mx.unsqueeze(-1)
        g_scores = (g_d.unsqueeze(-1) / mask.sum(-1, keepdim=True)) * mask  # amax, ties split
        g_scores = g_scores + torch.zeros_like(scores).scatter_add_(
            -1, self.act, (-g_d).unsqueeze(-1)
        )  # - chosen (gather)
        grad_data = self._accumulate(self.flat_rows, g_scores, size).reshape(q.shape)
        if r is None:
            return data, terms, total, grad_data
        # each penalty has its own J*Q node in autograd's graph: the later-built (state-only)
        # sends its contributions to q first, then L1's, then the data term's
        parts: list[Tensor] = []
        if dev is not None:
            g_r2 = self._state_only_backward(one * w2, dev)
            parts += self._reward_backward(g_r2, saved, size)
        if w != 0:
            g_r = (((one * w).expand(r.shape)) / r.numel()) * r.sgn()  # mean of |r|
            parts += self._reward_backward(g_r, saved, size)
        grad = parts[0]
        for part in parts[1:]:
            grad = grad + part
        return data, terms, total, grad + grad_data


class BoostedRCALTrainer(ClassifTrainer):
    """Boosted RCAL (the RCAL paper's nonparametric form; SPEC section 7).

    Functional subgradient descent: at step t, the subgradient ``g`` of the criterion with respect
    to the scores at every (s, a) of the points (all states when the model is known; else the
    states of D_CE ∪ D_R and their successors) is fitted by a regression tree ``h_t`` on (state
    input, one-hot action), normalised to unit RMS, and ``Q <- Q - alpha_t h_t`` with
    ``alpha_t = step_scale / (t + 1)``. As linear RCAL, it first boosts the Classif criterion
    (``classif_steps``), then adds ``lam * L1Sparsity`` (and any extra constraint). The best
    iterate of each phase (a prefix of the ensemble) is kept. Tabular (integer) states only.

    Boosting is not a torch optimiser, so this trainer runs its functional loop in
    :meth:`build_score` and returns a fitted :class:`~lfd_torch.scores.BoostedScore`; it logs the
    same tags as the base loop (when its logger is enabled).

    Fast path, same numbers: for its own criterion (Classif's data term, ``L1Sparsity`` alone
    or followed by :class:`~lfd_torch.trainers.constraints.StateOnlyReward`, an unbatched model
    or none) the gradient is computed by hand (:class:`_Criterion`) instead
    of by autograd; the trees are fitted by :class:`~lfd_torch.trees.RegressionTreeFitter`
    (scikit-learn's builder without its per-call checks); each tree's predictions on the points
    are kept, and the fitted score is given the table of its points. A subclass that overrides
    ``data_loss`` or ``objective``, or any other constraint, takes the autograd path, as does
    ``reference=True`` (autograd and scikit-learn's ``fit``: the reference the fast path is
    tested against).
    """

    name = "rcal-boosted"

    def __init__(
        self,
        *,
        features: StateFeatures,
        lam: float = 0.1,
        steps: int = 100,
        classif_steps: int | None = None,
        max_depth: int | None = 6,
        step_scale: float = 1.0,
        extra_constraints: Sequence[tuple[RewardConstraint, ConstraintWeight]] = (),
        reference: bool = False,
        **kwargs: Unpack[BoostOptions],
    ) -> None:
        if lam < 0:
            raise ValueError(f"lam must be >= 0, got {lam}")
        super().__init__(
            constraints=[(L1Sparsity(), lam), *extra_constraints],
            steps=steps,
            **kwargs,
        )
        if self.batch_size is not None:
            raise ValueError(
                "boosted RCAL fits each tree on all its points; batch_size applies to gradient "
                "trainers only, pass batch_size=None"
            )
        self.features = features
        self.lam = lam
        self.classif_steps = steps if classif_steps is None else classif_steps
        self.max_depth = max_depth
        self.step_scale = step_scale
        self.reference = reference

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module:
        if batch.n_states is None or batch.expert.states.dtype.is_floating_point:
            raise ValueError("boosted RCAL works on tabular (integer) states")
        d_r = batch.transitions
        if mdp is not None:
            points = torch.arange(batch.n_states)
        else:
            points = torch.unique(torch.cat([batch.expert.states, d_r.states, d_r.next_states]))
        position = torch.full((batch.n_states,), -1, dtype=torch.long)
        position[points] = torch.arange(len(points))
        score = BoostedScore(self.features, batch.n_actions)
        # scikit-learn trees split on float32 inputs (they cast whatever they get): cast once
        # here and skip their per-call input checks (same trees, same predictions)
        design = np.ascontiguousarray(score.design(points).numpy().astype(np.float32))
        preds: list[Tensor] = []
        criterion = self._hand_gradient(position, batch, mdp)
        self._boost(
            score, design, preds, position, batch, mdp, self.classif_steps, False, 0, criterion
        )
        if any(callable(w) or w != 0 for _, w in self.constraints):
            self._boost(
                score,
                design,
                preds,
                position,
                batch,
                mdp,
                self.steps,
                True,
                self.classif_steps,
                criterion,
            )
        if not self.reference:
            # the table of the points, summed as BoostedScore.forward sums it (same bits)
            score.remember(points, self._current(score, preds, (len(points), batch.n_actions)))
        return score

    def gradient_steps(self) -> int:
        return 0  # boosting happens in build_score: nothing is left for the torch loop

    def _hand_gradient(
        self, position: Tensor, batch: Batch, mdp: TabularMDP | None
    ) -> _Criterion | None:
        """The hand-written criterion when it is this trainer's criterion, else None."""
        kinds = [type(c) for c, _ in self.constraints]
        own = (
            not self.reference
            and type(self).data_loss is ClassifTrainer.data_loss
            and type(self).objective is GradientTrainer.objective
            and kinds in ([L1Sparsity], [L1Sparsity, StateOnlyReward])
            and (mdp is None or not mdp.batch_shape)
            and position.device.type == "cpu"
        )
        if own and kinds[1:] and mdp is None and batch.transitions.states.dtype.is_floating_point:
            own = False  # StateOnlyReward's own error for continuous states
        if not own:
            return None
        return _Criterion(position, batch, mdp, self.margin, state_only=len(kinds) == 2)

    def tree_fitter(self) -> RegressionTreeFitter:
        """What fits each round's tree: ``fit(design, target) -> tree``, the tree predicting
        with ``predict(x, check_input=False)``; scikit-learn's regressor by default."""
        return RegressionTreeFitter(self.max_depth, self.seed)

    @staticmethod
    def _current(score: BoostedScore, preds: list[Tensor], shape: tuple[int, int]) -> Tensor:
        out = torch.zeros(shape, dtype=torch.float64)
        for step, p in zip(score.steps[: score.n_used], preds[: score.n_used], strict=True):
            out += step * p
        return out

    def _boost(
        self,
        score: BoostedScore,
        design: np.ndarray,
        preds: list[Tensor],
        position: Tensor,
        batch: Batch,
        mdp: TabularMDP | None,
        n_steps: int,
        constrained: bool,
        offset: int,
        criterion: _Criterion | None = None,
    ) -> None:
        shape = (design.shape[0] // batch.n_actions, batch.n_actions)
        fitter = None if self.reference else self.tree_fitter()
        logging = self.logger.enabled
        names = self.constraint_names()
        values = self._current(score, preds, shape)
        best, best_n = math.inf, score.n_used
        for t in range(n_steps + 1):
            if criterion is not None:
                # the hand-written gradient: the numbers autograd gives (see _Criterion)
                ws = [
                    constraint_weight(weight, offset + t) if constrained else 0
                    for _, weight in self.constraints
                ]
                data, terms, total, grad = criterion(values, *ws)
                constraint = torch.zeros((), dtype=total.dtype)
                if constrained:
                    self.penalties = {}
                    for name, term in zip(names, terms, strict=True):
                        if term is not None:
                            self.penalties[name] = term
                            constraint = constraint + term
            else:
                q = values.clone().requires_grad_(True)
                point_score = _PointScore(q, position)
                if constrained:  # the base class's objective: data term + weighted constraints
                    total, data, constraint = self.objective(point_score, batch, mdp, offset + t)
                else:  # the Classif warm start
                    total = data = self.data_loss(point_score, batch, mdp)
                    constraint = torch.zeros((), dtype=total.dtype)
            value = total.item()
            if not math.isfinite(value):
                raise FloatingPointError(f"{self.name}: the criterion became {value}")
            if _improves(value, best):
                best, best_n = value, score.n_used
            if logging and (t % self.log_every == 0 or t == n_steps):
                self.logger.scalars(
                    {
                        "loss/total": value,
                        "loss/margin": data.item(),
                        "loss/constraint": constraint.item(),
                        **(self.penalty_scalars() if constrained else {}),
                    },
                    offset + t,
                )
            if t == n_steps:
                break
            if criterion is None:
                (grad,) = torch.autograd.grad(total, q)
            rms = grad.pow(2).mean().sqrt()
            if rms.item() == 0:
                break
            target = (-grad / rms).reshape(-1).numpy()
            if fitter is None:  # the reference: scikit-learn's own fit and predict
                from sklearn.tree import DecisionTreeRegressor

                tree = DecisionTreeRegressor(max_depth=self.max_depth, random_state=self.seed)
                tree.fit(design, target, check_input=False)
                pred = torch.as_tensor(tree.predict(design, check_input=False)).reshape(shape)
            else:
                tree = fitter.fit(design, target)
                pred = torch.as_tensor(predict_tree(tree, design)).reshape(shape)
            step = self.step_scale / (t + 1)
            del preds[score.n_used :]
            score.add(tree, step)
            preds.append(pred)
            values = values + step * pred
        score.n_used = best_n
