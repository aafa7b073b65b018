"""`--constraint NAME[:WEIGHT]`: reward priors from the command line (RCAL, and CSI's RCAL step).

The CLI's run must be the Python API's: the same trainer with the same extra constraints gives
the same policy bit for bit; bad constraints end in one line and exit code 2.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lfd_torch import train
from lfd_torch.evaluation import normalized_error
from lfd_torch.features import TabularFeatures
from lfd_torch.scores import LinearScore
from lfd_torch.trainers import (
    Batch,
    L2Reward,
    RCALTrainer,
    RewardConstraint,
    StateOnlyPairReward,
    StateOnlyReward,
    implied_reward,
)

FAST = [
    "--steps",
    "20",
    "--no-progress",
    "--expert-horizon",
    "10",
    "--nonexpert-trajectories",
    "30",
]


class NeighbourSmoothness(RewardConstraint):
    """The README's example: neighbouring grid states get similar rewards."""

    name = "neighbour_smoothness"

    def __init__(self, coords: np.ndarray) -> None:
        c = torch.tensor(coords)
        self.pairs = ((c[:, None] - c[None]).abs().sum(-1) == 1).nonzero().T

    @classmethod
    def from_problem(cls, problem: train.Problem) -> NeighbourSmoothness:
        return cls(problem.coords)

    def penalty(self, score, batch, mdp):
        r = implied_reward(score, batch, mdp)
        i, j = self.pairs
        return (r[i] - r[j]).abs().mean()


class NotAConstraint:
    pass


def _run(argv: list[str], capsys) -> tuple[int, str]:
    rc = train.main(argv)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "extra"),
    [
        (["--constraint", "state-only:10"], lambda p: [(StateOnlyReward(), 10.0)]),
        (["--constraint", "state-only"], lambda p: [(StateOnlyReward(), 10.0)]),  # default 10
        (
            ["--constraint", "l2:0.5", "--constraint", "state-only:2", "--no-known-dynamics"],
            lambda p: [(L2Reward(), 0.5), (StateOnlyReward(), 2.0)],
        ),
        (
            ["--constraint", "state-only-pairs", "--no-known-dynamics"],
            lambda p: [(StateOnlyPairReward(), 10.0)],
        ),
        (
            ["--constraint", "tests.test_constraint_cli:NeighbourSmoothness:3"],
            lambda p: [(NeighbourSmoothness(p.coords), 3.0)],
        ),
    ],
)
def test_cli_constraints_are_the_python_apis(flags, extra, tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    rc, err = _run([*FAST, *flags, "--out", str(out)], capsys)
    assert rc == 0, err
    cfg = train.parse_config([*FAST, *flags])
    problem = train.make_problem(cfg)
    batch = Batch(problem.expert, problem.transitions, 5, 0.9, 100)
    model = problem.mdp if cfg.known_dynamics else None
    result = RCALTrainer(
        score=LinearScore(TabularFeatures(100), 5),
        lam=0.1,
        extra_constraints=extra(problem),
        steps=20,
        progress=False,
    ).fit(batch, mdp=model)
    policy = np.load(out / "policy.npy", allow_pickle=False)
    assert np.array_equal(policy, result.policy.numpy())
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["T"] == pytest.approx(float(normalized_error(problem.mdp, result.policy)))
    assert json.loads((out / "config.json").read_text())["constraint"] == [
        f for f in flags if f != "--constraint" and not f.startswith("--no")
    ]


def test_l1_sets_rcals_lambda(tmp_path: Path, capsys) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert _run([*FAST, "--constraint", "l1:0.5", "--out", str(a)], capsys)[0] == 0
    assert _run([*FAST, "--lam", "0.5", "--out", str(b)], capsys)[0] == 0
    assert np.array_equal(np.load(a / "policy.npy"), np.load(b / "policy.npy"))
    # config.json holds the lambda that ran, with the l1 entry folded into it: fed back, the
    # same run
    config = json.loads((a / "config.json").read_text())
    assert config["lam"] == 0.5 and config["constraint"] == []
    assert config == {**json.loads((b / "config.json").read_text()), "out": str(a)}
    rc, err = _run(
        [*FAST, "--lam", "0.2", "--constraint", "l1", "--out", str(tmp_path / "c")], capsys
    )
    assert rc == 2 and "both set RCAL's lambda" in err and not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    ("value", "pattern"),
    [
        ("sparsity", r"unknown name 'sparsity'"),
        ("state-only:-1", r"weight must be finite and >= 0"),
        ("state-only:nan", r"weight must be finite and >= 0"),
        ("l2:heavy", r"the weight 'heavy' is not a number"),
        ("no_such_module_xyz:Thing", r"cannot import no_such_module_xyz:Thing"),
        ("tests.test_constraint_cli:NotAConstraint", r"is not a RewardConstraint subclass"),
        ("tests.broken_constraint_module:Thing", r"cannot import tests.broken_constraint_module"),
    ],
)
def test_bad_constraints_exit_2_in_one_line(value: str, pattern: str, tmp_path: Path, capsys):
    import re

    out = tmp_path / "r"
    rc, err = _run([*FAST, "--constraint", value, "--out", str(out)], capsys)
    assert rc == 2 and re.search(pattern, err), err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".r.*"))


def test_constraints_apply_to_rcal_only(tmp_path: Path, capsys) -> None:
    rc, err = _run(
        [*FAST, "--algo", "classif", "--constraint", "l2", "--out", str(tmp_path / "r")], capsys
    )
    assert rc == 2 and "--constraint applies to RCAL" in err
