"""RCAL's own steps after the Classif warm start: with Adam, a tenth of the warm start's
learning rate, so that the penalty reaches the result (a fresh Adam at the warm start's rate
threw a converged network off, and the best iterate kept was the warm start itself)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from lfd_torch import train
from lfd_torch.features import CoordinateFeatures
from lfd_torch.scores import LinearScore, MLPScore
from lfd_torch.trainers import ClassifTrainer, RCALTrainer
from lfd_torch.trainers.base import RunLogger
from tests.conftest import small_problem

ROOT = Path(__file__).resolve().parents[2]
CARTPOLE = ROOT / "docs" / "experts" / "CartPole-v1.npz"


def _mlp(g: object) -> MLPScore:
    return MLPScore(CoordinateFeatures(g.coords), 5, generator=torch.Generator().manual_seed(0))


def test_the_learning_rate_of_each_phase() -> None:
    _, _, g = small_problem()
    adam = RCALTrainer(score=_mlp(g), optimizer="adam")
    assert adam.loop_lr() == pytest.approx(1e-3)  # Adam's 1e-2, a tenth
    assert RCALTrainer(score=_mlp(g), optimizer="adam", lr=0.05).loop_lr() == pytest.approx(5e-3)
    assert RCALTrainer(score=_mlp(g), optimizer="adam", finetune_lr=0.02).loop_lr() == 0.02
    # the warm start is a Classif trainer with RCAL's options: the run's own lr
    warm = adam.clone(ClassifTrainer, constraints=())
    assert warm.loop_lr() == pytest.approx(1e-2)
    # the authors' normalised subgradient: lr in both phases, no second rate
    linear = LinearScore(CoordinateFeatures(g.coords), 5)
    assert RCALTrainer(score=linear).loop_lr() == 3.0
    with pytest.raises(ValueError, match="finetune_lr is Adam's"):
        RCALTrainer(score=linear, finetune_lr=1e-3)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="finetune_lr must be a finite number > 0"):
            RCALTrainer(score=_mlp(g), optimizer="adam", finetune_lr=bad)


def test_rcal_improves_on_its_warm_start_from_one_cartpole_episode(tmp_path: Path) -> None:
    """The first shipped expert episode (500 transitions) and 200 random ones: RCAL's objective
    at its result is well below its value at the Classif warm start, and the network moved.
    At the warm start's own rate (1e-2) the objective rose from the first step on, and the
    result was the warm start, weight for weight."""
    cfg = train.TrainConfig(
        env="CartPole-v1",
        demos=str(CARTPOLE),
        demo_episodes=1,
        algo="rcal",
        score="mlp",
        no_progress=True,
        out=str(tmp_path / "r"),
    )
    train.check_config(cfg)
    problem = train.make_problem(cfg)
    logger = RunLogger(None)
    warm = train.make_trainer(dataclasses.replace(cfg, algo="classif"), problem, logger)
    trainer, batch, model = train._fit_inputs(cfg, problem, logger, None)
    warm_result = warm.fit(batch, mdp=model)
    trainer.warm_start = warm_result  # the same warm start, fitted once for both checks
    result = trainer.fit(batch, mdp=model)
    with torch.no_grad():
        at_warm = trainer.objective(warm_result.score, batch, model)[0].item()
        at_result = trainer.objective(result.score, batch, model)[0].item()
    assert at_result < at_warm - 0.01, (at_warm, at_result)
    moved = [
        not torch.equal(a, b)
        for a, b in zip(
            warm_result.score.state_dict().values(), result.score.state_dict().values(), strict=True
        )
    ]
    assert any(moved)


def test_config_json_records_the_rate_of_rcal_s_own_steps(tmp_path: Path) -> None:
    base = ["--no-progress", "--steps", "5"]
    runs = {
        "mlp": (["--score", "mlp"], 1e-3),
        "mlp-lr": (["--score", "mlp", "--lr", "0.02"], 2e-3),
        "mlp-given": (["--score", "mlp", "--rcal-lr", "0.004"], 0.004),
        "linear": ([], None),  # the subgradient: --lr in both phases
        "linear-given": (["--rcal-lr", "0.004"], None),  # ignored there, as --lam by Classif
        "classif-given": (["--algo", "classif", "--score", "mlp", "--rcal-lr", "0.004"], None),
    }
    for name, (flags, expected) in runs.items():
        out = tmp_path / name
        assert train.main([*base, *flags, "--out", str(out)]) == 0
        config = json.loads((out / "config.json").read_text())
        assert (
            config["rcal_lr"] == pytest.approx(expected) if expected else config["rcal_lr"] is None
        )
