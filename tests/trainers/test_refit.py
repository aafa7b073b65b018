"""Fitting a trainer twice gives what a fresh trainer gives (same seed, same numbers).

A trainer must not carry state from one fit into the next: linear RCAL used to continue from
the parameters its first fit had trained, and boosted RCAL skipped its constrained phase on the
second fit. Every learner is checked with and without the model.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
import torch

from lfd_torch.features import CoordinateFeatures, TabularFeatures
from lfd_torch.scores import LinearScore, MLPScore
from lfd_torch.trainers import (
    BoostedRCALTrainer,
    ClassifTrainer,
    CSITrainer,
    MMPTrainer,
    MWALTrainer,
    ProjTrainer,
    RCALTrainer,
    SCIRLTrainer,
    TreeTrainer,
)
from tests.conftest import small_problem


def _coords(g: Any) -> CoordinateFeatures:
    return CoordinateFeatures(g.coords)


def _mlp() -> MLPScore:
    return MLPScore(
        TabularFeatures(100), 5, hidden=(8,), generator=torch.Generator().manual_seed(1)
    )


MAKERS: dict[str, Callable[[Any], Any]] = {
    "classif": lambda g: ClassifTrainer(score=LinearScore(TabularFeatures(100), 5), steps=30),
    "classif-mlp": lambda g: ClassifTrainer(score=_mlp(), steps=30),
    "rcal": lambda g: RCALTrainer(score=LinearScore(TabularFeatures(100), 5), steps=30),
    "rcal-mlp-minibatch": lambda g: RCALTrainer(score=_mlp(), steps=20, batch_size=16),
    "rcal-boosted": lambda g: BoostedRCALTrainer(features=_coords(g), steps=4, max_depth=3),
    "tree": lambda g: TreeTrainer(features=_coords(g)),
    "csi": lambda g: CSITrainer(
        score_trainer=RCALTrainer(score=LinearScore(TabularFeatures(100), 5), steps=20),
        head="ridge",
        features=TabularFeatures(100),
    ),
    "scirl": lambda g: SCIRLTrainer(features=TabularFeatures(100), steps=30),
    "proj": lambda g: ProjTrainer(features=TabularFeatures(100), n_iterations=3),
    "mwal": lambda g: MWALTrainer(features=TabularFeatures(100), n_iterations=3),
    "mmp": lambda g: MMPTrainer(features=TabularFeatures(100), n_iterations=3),
}


def _same(a: Any, b: Any) -> None:
    for name in ("policy", "reward"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert torch.equal(x, y), name


@pytest.mark.parametrize("known", [True, False], ids=["model", "samples"])
@pytest.mark.parametrize("name", sorted(MAKERS))
def test_fit_twice_equals_a_fresh_fit(name: str, known: bool) -> None:
    batch, mdp, g = small_problem(0)
    model = mdp if known else None
    trainer = MAKERS[name](g)
    first = trainer.fit(batch, mdp=model)
    second = trainer.fit(batch, mdp=model)
    fresh = MAKERS[name](g).fit(batch, mdp=model)
    _same(first, fresh)
    _same(second, fresh)
