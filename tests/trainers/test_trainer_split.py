"""Trainer / GradientTrainer: only the learners with a torch loop take loop options."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch.data import Batch, sample_mdp
from lfd_torch.envs import make_garnet
from lfd_torch.features import TabularFeatures
from lfd_torch.scores import LinearScore
from lfd_torch.trainers import (
    ClassifTrainer,
    CSITrainer,
    FitResult,
    GradientTrainer,
    MMPTrainer,
    RCALTrainer,
    SCIRLTrainer,
    Trainer,
    TreeTrainer,
)

GARNET = make_garnet(2, gamma=0.9, seed=5)
PSI = TabularFeatures(GARNET.n_states)


def _batch() -> Batch:
    rng = np.random.default_rng(0)
    d_e = sample_mdp(GARNET.mdp, GARNET.expert_policy, n_trajectories=3, horizon=20, rng=rng)
    return Batch(d_e, d_e, GARNET.n_actions, 0.9, GARNET.n_states)


@pytest.mark.parametrize(
    "make",
    [
        lambda **k: TreeTrainer(features=PSI, **k),
        lambda **k: MMPTrainer(features=PSI, **k),
        lambda **k: CSITrainer(score_trainer=ClassifTrainer(score=LinearScore(PSI, 5)), **k),
    ],
)
def test_learners_without_an_optimiser_take_no_loop_options(make) -> None:
    trainer = make()
    assert not isinstance(trainer, GradientTrainer) and trainer.gradient_steps() == 0
    for option in ({"steps": 10}, {"optimizer": "adam"}, {"lr": 0.1}, {"margin": 2.0}):
        with pytest.raises(TypeError):
            make(**option)


def test_the_gradient_learners_are_gradient_trainers() -> None:
    for trainer in (
        ClassifTrainer(score=LinearScore(PSI, 5), steps=7),
        RCALTrainer(score=LinearScore(PSI, 5), steps=7),
        SCIRLTrainer(features=PSI, steps=7),
    ):
        assert isinstance(trainer, GradientTrainer) and trainer.gradient_steps() == 7


def test_a_learner_on_the_base_class_needs_only_build_score_and_finish() -> None:
    """The most frequent expert action of each state: a Trainer with no torch loop, fitted,
    timed and scored by the base class (the policy checked by hand on the data)."""

    class Majority(Trainer):
        def finish(self, score, batch, mdp) -> FitResult:
            counts = torch.zeros(batch.n_states, batch.n_actions, dtype=torch.float64)
            counts.index_put_(
                (batch.expert.states, batch.expert.actions),
                torch.ones(len(batch.expert), dtype=torch.float64),
                accumulate=True,
            )
            best = counts == counts.amax(-1, keepdim=True)
            return FitResult(score=None, policy=best / best.sum(-1, keepdim=True))

    batch = _batch()
    result = Majority(seed=3).fit(batch, evaluate=lambda pi: {"T": float(pi.sum())})
    s, a = int(batch.expert.states[0]), int(batch.expert.actions[0])
    seen = batch.expert.actions[batch.expert.states == s]
    assert result.policy[s, a] > 0 and result.policy[s, a] == pytest.approx(
        1.0 / int((torch.bincount(seen, minlength=5) == torch.bincount(seen).max()).sum())
    )
    assert result.metrics["T"] == pytest.approx(GARNET.n_states)  # rows sum to 1
    assert result.metrics["seconds"] >= 0
