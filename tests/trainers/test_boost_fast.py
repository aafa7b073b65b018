"""Boosted RCAL's fast path gives the reference's numbers, bit for bit.

The fast path computes the criterion's gradient by hand (``_Criterion``), calls scikit-learn's
tree builder itself (:class:`~lfd_torch.trees.RegressionTreeFitter`) and hands the fitted score
the table of its points (:meth:`~lfd_torch.scores.BoostedScore.remember`). Each is checked
against what it replaces: autograd on random tables (ties included, where ``amax`` splits its
gradient evenly), scikit-learn's ``fit`` on random targets (ties included), and the whole fit
against ``reference=True`` (autograd and scikit-learn's ``fit``, the code before the fast path).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.tree import DecisionTreeRegressor
from torch import Tensor

from lfd_torch.data import Batch, Transitions
from lfd_torch.features import CoordinateFeatures
from lfd_torch.logging import RunLogger
from lfd_torch.scores import BoostedScore
from lfd_torch.trainers.constraints import L1Sparsity, L2Reward, StateOnlyReward
from lfd_torch.trainers.rcal import BoostedRCALTrainer, _PointScore
from lfd_torch.trees import RegressionTreeFitter, _builder_matches, predict_tree
from tests.conftest import small_problem

TREE_ARRAYS = (
    "children_left",
    "children_right",
    "feature",
    "threshold",
    "missing_go_to_left",
    "value",
    "impurity",
    "n_node_samples",
    "weighted_n_node_samples",
)


def bits(x: torch.Tensor) -> torch.Tensor:
    """float64 as its bit patterns: equal bits, not merely equal values (0.0 is not -0.0)."""
    return x.detach().to(torch.float64).contiguous().view(torch.int64)


def _with_terminals(batch: Batch, every: int = 7) -> Batch:
    """``batch`` with every ``every``-th transition of D_R terminal (successor without value)."""
    d_r = batch.transitions
    terminated = torch.zeros(len(d_r.states), dtype=torch.bool)
    terminated[::every] = True
    fields = ("states", "actions", "next_states", "trajectory_ids", "steps", "truncated")
    d_r = Transitions(**{k: getattr(d_r, k) for k in fields}, terminated=terminated)
    return Batch(batch.expert, d_r, batch.n_actions, batch.gamma, batch.n_states)


def _points(batch: Batch, known: bool) -> tuple[Tensor, Tensor]:
    d_r = batch.transitions
    if known:
        points = torch.arange(batch.n_states)
    else:
        points = torch.unique(torch.cat([batch.expert.states, d_r.states, d_r.next_states]))
    position = torch.full((batch.n_states,), -1, dtype=torch.long)
    position[points] = torch.arange(len(points))
    return points, position


def _autograd(
    trainer: BoostedRCALTrainer,
    q: Tensor,
    position: Tensor,
    batch: Batch,
    mdp: Any,
    constrained: bool,
) -> tuple[float, float, Tensor]:
    """The reference: ``(total, data term, grad)`` as ``_boost`` computed them with autograd."""
    leaf = q.clone().requires_grad_(True)
    score = _PointScore(leaf, position)
    if constrained:
        total, data, _ = trainer.objective(score, batch, mdp, 0)
    else:
        total = data = trainer.data_loss(score, batch, mdp)
    (grad,) = torch.autograd.grad(total, leaf)
    return total.item(), data.item(), grad


PROBLEM = small_problem()


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    known=st.booleans(),
    ties=st.booleans(),
    terminals=st.booleans(),
    lam=st.sampled_from([0.0, 0.1, 0.37, 2.0]),
    margin=st.sampled_from([1.0, 0.5]),
    state_only=st.sampled_from([None, 0.0, 0.3, 10.0]),
)
def test_hand_gradient_is_autograds_bit_for_bit(
    seed: int,
    known: bool,
    ties: bool,
    terminals: bool,
    lam: float,
    margin: float,
    state_only: float | None,
) -> None:
    """L1 alone, or L1 then the state-only prior (None: no prior; 0.0: a prior of weight 0)."""
    batch, mdp, g = PROBLEM
    if terminals:
        batch = _with_terminals(batch)
    model = mdp if known else None
    _, position = _points(batch, known)
    n_points = int(position.max()) + 1
    extra = [] if state_only is None else [(StateOnlyReward(), state_only)]
    trainer = BoostedRCALTrainer(
        features=CoordinateFeatures(g.coords),
        lam=lam,
        steps=1,
        margin=margin,
        seed=0,
        extra_constraints=extra,
    )
    criterion = trainer._hand_gradient(position, batch, model)
    assert criterion is not None
    gen = np.random.default_rng(seed)
    if ties:  # few distinct values: tied maxima in every amax, zero residuals in |J*Q|
        q = torch.tensor(gen.integers(-2, 3, (n_points, 5)) * 0.5)
    else:
        q = torch.tensor(gen.standard_normal((n_points, 5)))
    for constrained in (False, True):
        total, data, grad = _autograd(trainer, q, position, batch, model, constrained)
        weights = [lam] + ([] if state_only is None else [state_only])
        d, terms, tot, hand = criterion(q, *[w if constrained else 0.0 for w in weights])
        assert torch.equal(bits(hand), bits(grad))
        assert (tot.item(), d.item()) == (total, data)
        assert [t is None for t in terms] == [not constrained or w == 0 for w in weights]
        if constrained:  # each term is the trainer's weighted penalty, bit for bit
            trainer.objective(_PointScore(q, position), batch, model, 0)
            names = trainer.constraint_names()
            got = {n: t.item() for n, t in zip(names, terms, strict=True) if t is not None}
            assert got == {n: t.item() for n, t in trainer.penalties.items()}


def test_hand_gradient_splits_tied_maxima_evenly() -> None:
    """A constant table: every action ties in every max, the gradient is spread evenly."""
    batch, mdp, g = PROBLEM
    _, position = _points(batch, True)
    trainer = BoostedRCALTrainer(features=CoordinateFeatures(g.coords), seed=0)
    criterion = trainer._hand_gradient(position, batch, mdp)
    assert criterion is not None
    q = torch.zeros(100, 5, dtype=torch.float64)
    for w in (0.0, 0.1):
        _, _, grad = _autograd(trainer, q, position, batch, mdp, w != 0)
        assert torch.equal(bits(criterion(q, w)[3]), bits(grad))


def test_the_autograd_path_is_kept_for_other_criteria() -> None:
    batch, mdp, g = PROBLEM
    _, position = _points(batch, True)
    coords = CoordinateFeatures(g.coords)

    class OwnLoss(BoostedRCALTrainer):
        def data_loss(self, score: Any, batch: Batch, mdp: Any) -> Tensor:
            return super().data_loss(score, batch, mdp) * 2

    others = [
        BoostedRCALTrainer(features=coords, extra_constraints=[(L2Reward(), 0.1)]),
        BoostedRCALTrainer(features=coords, extra_constraints=[(L1Sparsity(), 0.1)]),
        BoostedRCALTrainer(features=coords, reference=True),
        OwnLoss(features=coords),
    ]
    for trainer in others:
        assert trainer._hand_gradient(position, batch, mdp) is None
    own = BoostedRCALTrainer(features=coords, lam=0.0)
    assert own._hand_gradient(position, batch, mdp) is not None
    prior = BoostedRCALTrainer(features=coords, extra_constraints=[(StateOnlyReward(), 10.0)])
    assert prior._hand_gradient(position, batch, mdp) is not None  # CSI+state-only's step
    first = BoostedRCALTrainer(features=coords, lam=0.0)
    first.constraints = [(StateOnlyReward(), 1.0), (L1Sparsity(), 0.1)]  # another order
    assert first._hand_gradient(position, batch, mdp) is None


# --------------------------------------------------------------------------- trees


def test_the_builder_check_passes_on_this_scikit_learn() -> None:
    assert _builder_matches()


@pytest.mark.parametrize("seed", [0, 3, 123456])
@pytest.mark.parametrize("depth", [1, 3, 6, None])
@pytest.mark.parametrize("ties", [False, True])
def test_fitter_gives_scikit_learns_tree(seed: int, depth: int | None, ties: bool) -> None:
    gen = np.random.default_rng(seed + (depth or 0))
    n = 300
    x = np.concatenate([gen.integers(0, 6, (n, 3)), np.eye(5)[gen.integers(0, 5, n)]], axis=1)
    x = np.ascontiguousarray(x, dtype=np.float32)
    fitter = RegressionTreeFitter(depth, seed)
    assert fitter.direct
    for _ in range(3):  # the fitter is reused: each tree as a fresh scikit-learn fit
        y = np.round(gen.standard_normal(n), 1) if ties else gen.standard_normal(n)
        ref = DecisionTreeRegressor(max_depth=depth, random_state=seed)
        ref.fit(x, y, check_input=False)
        mine = fitter.fit(x, y)
        assert type(mine) is DecisionTreeRegressor
        assert sorted(vars(mine)) == sorted(vars(ref))
        assert mine.get_params() == ref.get_params()
        for k in TREE_ARRAYS:
            assert np.array_equal(getattr(mine.tree_, k), getattr(ref.tree_, k)), k
        assert np.array_equal(predict_tree(mine, x), ref.predict(x))
        assert np.array_equal(mine.predict(x), ref.predict(x))


def test_fitter_without_seed_uses_scikit_learns_fit() -> None:
    fitter = RegressionTreeFitter(3, None)
    assert not fitter.direct
    x = np.arange(40, dtype=np.float32).reshape(20, 2)
    tree = fitter.fit(x, np.arange(20.0))
    assert tree.tree_.max_depth <= 3


# --------------------------------------------------------------------------- whole fits


class Recorder(RunLogger):
    """Records the scalars in memory (enabled without a logdir)."""

    def __init__(self) -> None:
        super().__init__(None)
        self.rows: list[tuple[str, float, int]] = []

    @property
    def enabled(self) -> bool:
        return True

    def scalar(self, tag: str, value: float, step: int) -> None:
        self.rows.append((tag, float(value), step))


def _fit(known: bool, reference: bool, terminals: bool = False, **kwargs: Any) -> Any:
    batch, mdp, g = PROBLEM
    if terminals:
        batch = _with_terminals(batch)
    trainer = BoostedRCALTrainer(
        features=CoordinateFeatures(g.coords), seed=0, reference=reference, **kwargs
    )
    return trainer.fit(batch, mdp=mdp if known else None), trainer


@pytest.mark.parametrize(
    ("known", "terminals", "kwargs"),
    [
        (True, False, {"steps": 30, "lam": 0.1}),
        (False, False, {"steps": 30, "lam": 0.1}),
        (False, True, {"steps": 20, "lam": 0.5, "max_depth": 3}),
        (True, False, {"steps": 15, "lam": lambda step: 0.05 * (step % 3)}),
        (True, False, {"steps": 10, "lam": 0.0, "classif_steps": 25}),
        # CSI+state-only's RCAL step: L1 then the state-only prior, exact and sampled
        (True, False, {"steps": 20, "lam": 0.1, "extra_constraints": [(StateOnlyReward(), 10.0)]}),
        (False, True, {"steps": 20, "lam": 0.1, "extra_constraints": [(StateOnlyReward(), 1.0)]}),
        (True, False, {"steps": 10, "lam": 0.0, "extra_constraints": [(StateOnlyReward(), 2.0)]}),
    ],
)
def test_fast_fit_is_the_reference_fit(known: bool, terminals: bool, kwargs: dict) -> None:
    lam = kwargs.pop("lam")
    fits = []
    for reference in (False, True):
        result, trainer = None, None
        if callable(lam):  # a schedule as L1Sparsity's weight
            batch, mdp, g = PROBLEM
            trainer = BoostedRCALTrainer(
                features=CoordinateFeatures(g.coords),
                seed=0,
                reference=reference,
                logger=Recorder(),
                **kwargs,
            )
            trainer.constraints = [(L1Sparsity(), lam)]
            result = trainer.fit(batch, mdp=mdp if known else None)
        else:
            result, trainer = _fit(
                known, reference, terminals, lam=lam, logger=Recorder(), **kwargs
            )
        fits.append((result, trainer))
    (fast, t_fast), (ref, t_ref) = fits
    a, b = fast.score, ref.score
    assert isinstance(a, BoostedScore) and isinstance(b, BoostedScore)
    assert (a.n_used, a.steps) == (b.n_used, b.steps)
    assert len(a.trees) == len(b.trees) > 0
    for ta, tb in zip(a.trees, b.trees, strict=True):
        for k in TREE_ARRAYS:
            assert np.array_equal(getattr(ta.tree_, k), getattr(tb.tree_, k)), k
    assert torch.equal(fast.policy, ref.policy)
    states = torch.arange(100)
    assert torch.equal(bits(a(states)), bits(b(states)))
    assert t_fast.logger.rows == t_ref.logger.rows
    assert {tag for tag, _, _ in t_fast.logger.rows} >= {"loss/total", "loss/margin"}


def test_nothing_is_logged_per_round_when_the_logger_is_off() -> None:
    class Counter(RunLogger):
        calls = 0

        def scalars(self, values: Any, step: int) -> None:
            Counter.calls += 1

    batch, mdp, g = PROBLEM
    trainer = BoostedRCALTrainer(
        features=CoordinateFeatures(g.coords), steps=5, seed=0, logger=Counter(None)
    )
    trainer.build_score(batch, mdp)
    assert Counter.calls == 0


# --------------------------------------------------------------------------- the score's table


def test_remembered_table_gives_the_computed_rows() -> None:
    (fit, _), (ref, _) = _fit(False, False, steps=8), _fit(False, True, steps=8)
    score, plain = fit.score, ref.score
    assert score._remembered() is not None and plain._remembered() is None
    states = torch.tensor([3, 3, 0, 99, 17, 3, 42, 0])  # repeats, points and others
    assert torch.equal(bits(score(states)), bits(plain(states)))
    assert torch.equal(bits(score.table(100)), bits(plain.table(100)))
    # a changed ensemble forgets the table
    score.n_used -= 1
    plain.n_used -= 1
    assert score._remembered() is None
    assert torch.equal(bits(score(states)), bits(plain(states)))
    # a loaded state forgets it too
    fresh = BoostedScore(score.features, 5)
    fresh.load_state_dict(plain.state_dict())
    assert fresh._remembered() is None
    assert torch.equal(bits(fresh(states)), bits(plain(states)))
