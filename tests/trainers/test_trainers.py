"""Trainers: exact truths on full-coverage data, RCAL's relation to Classif, the optimiser."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from lfd_torch.data import Transitions
from lfd_torch.envs import make_garnet
from lfd_torch.evaluation import normalized_error
from lfd_torch.features import CoordinateFeatures, TabularFeatures
from lfd_torch.losses import large_margin
from lfd_torch.mdp import TabularMDP, j_star
from lfd_torch.scores import LinearScore, MLPScore
from lfd_torch.trainers import (
    Batch,
    ClassifTrainer,
    NormalizedSubgradient,
    RCALTrainer,
    RewardConstraint,
    StateOnlyReward,
    TreeTrainer,
    implied_reward,
)
from tests.conftest import small_problem


def full_coverage(seed: int = 0) -> tuple[Batch, TabularMDP, object]:
    """The expert demonstrated once in every state of a d=2 Garnet."""
    g = make_garnet(2, seed=seed)
    s = np.arange(g.n_states)
    a = g.expert_actions.numpy()
    nxt = g.mdp.next_states.numpy()[s, a, 0]
    d = Transitions.from_numpy(
        states=s, actions=a, next_states=nxt, trajectory_ids=s, steps=np.zeros_like(s)
    )
    return Batch(d, d, g.n_actions, g.gamma, g.n_states), g.mdp, g


@pytest.mark.parametrize("optimizer", ["subgradient", "adam"])
def test_classif_on_full_coverage_is_exact(optimizer: str) -> None:
    batch, mdp, _ = full_coverage()
    trainer = ClassifTrainer(
        score=LinearScore(TabularFeatures(100), 5), steps=200, optimizer=optimizer
    )
    result = trainer.fit(batch, mdp=mdp)
    assert result.metrics["train_accuracy"] == 1.0
    assert normalized_error(mdp, result.policy).item() == pytest.approx(0.0, abs=1e-12)


def test_tree_on_full_coverage_is_exact() -> None:
    batch, mdp, g = full_coverage()
    result = TreeTrainer(features=CoordinateFeatures(g.coords)).fit(batch)
    assert result.metrics["train_accuracy"] == 1.0
    assert normalized_error(mdp, result.policy).item() == pytest.approx(0.0, abs=1e-12)


def test_rcal_with_lambda_zero_is_classif() -> None:
    batch, mdp, _ = small_problem()
    classif = ClassifTrainer(score=LinearScore(TabularFeatures(100), 5), steps=100).fit(batch)
    rcal = RCALTrainer(score=LinearScore(TabularFeatures(100), 5), lam=0.0, steps=100).fit(
        batch, mdp=mdp
    )
    assert torch.equal(classif.score.table(100), rcal.score.table(100))
    assert torch.equal(classif.policy, rcal.policy)


@pytest.mark.parametrize("known", [True, False])
def test_rcal_lowers_its_criterion_below_the_classif_start(known: bool) -> None:
    batch, mdp, _ = small_problem(1)
    model = mdp if known else None
    classif = ClassifTrainer(score=LinearScore(TabularFeatures(100), 5), steps=150).fit(batch)
    rcal_tr = RCALTrainer(score=LinearScore(TabularFeatures(100), 5), lam=0.1, steps=150)
    rcal = rcal_tr.fit(batch, mdp=model)

    def criterion(score: nn.Module) -> float:
        with torch.no_grad():
            return rcal_tr.objective(score, batch, model)[0].item()

    assert criterion(rcal.score) < criterion(classif.score)
    # the reward it implies is sparser than Classif's, on the true model
    q_c, q_r = classif.score.table(100).detach(), rcal.score.table(100).detach()
    assert j_star(mdp, q_r).abs().mean() < j_star(mdp, q_c).abs().mean()


def test_same_seed_same_numbers_mlp() -> None:
    batch, mdp, g = small_problem()

    def train(seed: int) -> dict[str, Tensor]:
        score = MLPScore(
            CoordinateFeatures(g.coords), 5, generator=torch.Generator().manual_seed(seed)
        )
        tr = RCALTrainer(score=score, steps=30, optimizer="adam", seed=seed)
        return tr.fit(batch).score.state_dict()

    first, second, other = train(0), train(0), train(1)
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert not all(torch.equal(first[k], other[k]) for k in first)


def test_normalized_subgradient_step_by_hand() -> None:
    p = nn.Parameter(torch.tensor([0.0, 0.0]))
    opt = NormalizedSubgradient([p], scale=3.0)
    p.grad = torch.tensor([3.0, 4.0])
    opt.step()  # alpha_0 = 3 / 1, g / ||g|| = [0.6, 0.8]
    torch.testing.assert_close(p.data, torch.tensor([-1.8, -2.4]))
    p.grad = torch.tensor([0.0, -2.0])
    opt.step()  # alpha_1 = 3 / 2
    torch.testing.assert_close(p.data, torch.tensor([-1.8, -0.9]))


def test_best_iterate_is_kept_and_patience_stops_early() -> None:
    batch, _, _ = small_problem()
    tr = ClassifTrainer(
        score=LinearScore(TabularFeatures(100), 5), steps=400, patience=5, log_every=1
    )
    result = tr.fit(batch)
    assert len(result.history) < 400
    final = large_margin(result.score(batch.expert.states), batch.expert.actions).item()
    assert final <= min(h["loss/margin"] for h in result.history) + 1e-12


def test_mid_training_scores_are_computed_only_when_logged(tmp_path) -> None:
    """``evaluate`` runs every ``eval_every`` steps for TensorBoard only; without a log the
    trainer skips those calls (the sweep's case) and the result does not change."""
    from lfd_torch.logging import RunLogger

    batch, mdp, _ = small_problem()
    calls: dict[str, int] = {}
    results = {}
    for name, logger in (("off", RunLogger(None)), ("on", RunLogger(tmp_path))):
        calls[name] = 0

        def evaluate(policy: Tensor, name: str = name) -> dict[str, float]:
            calls[name] += 1
            return {"T": float(normalized_error(mdp, policy))}

        tr = ClassifTrainer(
            score=LinearScore(TabularFeatures(100), 5), steps=100, eval_every=20, logger=logger
        )
        results[name] = tr.fit(batch, mdp=mdp, evaluate=evaluate)
        logger.close()
    assert calls == {"off": 1, "on": 1 + 4}  # the final score; with the log also t = 20..80
    assert torch.equal(results["off"].policy, results["on"].policy)
    assert results["off"].metrics["T"] == results["on"].metrics["T"]


def test_best_iterate_snapshot_keeps_a_non_tensor_extra_state() -> None:
    """A score with parameters and a dict extra state (e.g. fitted trees next to a linear
    part) trains: the best-iterate snapshot copies the dict instead of calling .detach() on it."""

    class Tagged(LinearScore):
        extra = {"format": 1, "trees": [torch.arange(3)]}  # one object, as a fitted ensemble

        def get_extra_state(self) -> dict:
            return self.extra

        def set_extra_state(self, state: dict) -> None:
            self.restored = state

    batch, _, _ = small_problem()
    score = Tagged(TabularFeatures(100), 5)
    result = ClassifTrainer(score=score, steps=20).fit(batch)
    assert torch.equal(result.score.restored["trees"][0], torch.arange(3))
    # the best iterate is a copy: a later change of the module's state cannot reach it
    assert result.score.restored is not score.extra


class ExplodingConstraint(RewardConstraint):
    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        return implied_reward(score, batch, mdp).sum() * float("inf")


def test_a_non_finite_objective_is_an_error() -> None:
    batch, mdp, _ = small_problem()
    tr = ClassifTrainer(
        score=LinearScore(TabularFeatures(100), 5),
        constraints=[(ExplodingConstraint(), 1.0)],
        steps=5,
    )
    with pytest.raises(FloatingPointError, match="lower the learning rate"):
        tr.fit(batch, mdp=mdp)


class NeighbourSmoothness(RewardConstraint):
    """The README's example: a Lipschitz-style penalty on the implied reward of grid neighbours."""

    def __init__(self, coords: np.ndarray) -> None:
        c = torch.as_tensor(np.array(coords))
        dist = (c[:, None, :] - c[None, :, :]).abs().sum(-1)
        self.pairs = (dist == 1).nonzero().T

    def penalty(self, score: nn.Module, batch: Batch, mdp: TabularMDP | None) -> Tensor:
        r = implied_reward(score, batch, mdp)  # [S, A] with the model
        i, j = self.pairs
        return (r[i] - r[j]).abs().mean()


def test_a_user_constraint_plugs_into_rcal() -> None:
    batch, mdp, g = small_problem()
    smooth = NeighbourSmoothness(g.coords)
    plain = RCALTrainer(score=LinearScore(TabularFeatures(100), 5), steps=100).fit(batch, mdp=mdp)
    with_c = RCALTrainer(
        score=LinearScore(TabularFeatures(100), 5),
        steps=100,
        extra_constraints=[(smooth, 1.0)],
    ).fit(batch, mdp=mdp)
    with torch.no_grad():
        assert smooth.penalty(with_c.score, batch, mdp) < smooth.penalty(plain.score, batch, mdp)


def test_each_constraint_is_logged_and_a_weight_may_follow_a_schedule() -> None:
    batch, mdp, _ = small_problem(0)

    def make(weight) -> RCALTrainer:
        return RCALTrainer(
            score=LinearScore(TabularFeatures(100), 5),
            lam=0.1,
            extra_constraints=[(StateOnlyReward(), weight)],
            steps=20,
            log_every=5,
            progress=False,
        )

    fixed = make(2.0).fit(batch, mdp=mdp)
    steps_seen: list[int] = []

    def schedule(step: int) -> float:
        steps_seen.append(step)
        return 2.0

    scheduled = make(schedule).fit(batch, mdp=mdp)
    # a constant schedule is the constant weight, bit for bit
    assert torch.equal(fixed.policy, scheduled.policy)
    # RCAL's own steps follow the 20 Classif steps on the axis the schedule sees
    assert min(steps_seen) == 20 and max(steps_seen) == 40
    rows = [r for r in fixed.history if "loss/constraint/state_only_reward" in r]
    assert rows, "the per-constraint tags are logged"
    for r in rows:
        parts = r["loss/constraint/l1_sparsity"] + r["loss/constraint/state_only_reward"]
        assert parts == pytest.approx(r["loss/constraint"], rel=1e-12)
    with pytest.raises(ValueError, match="weight schedule gave -1.0"):
        make(lambda step: -1.0).fit(batch, mdp=mdp)
    with pytest.raises(TypeError, match="a number or a schedule"):
        make("heavy")
