"""Reward priors as sweep lines: ``--constraints`` and ``BASE+PRIOR`` algorithm names."""

from __future__ import annotations

import dataclasses

import pytest

from lfd_torch.experiments.__main__ import build_parser, main, sweep_from_args
from lfd_torch.experiments.figures import (
    ALGORITHMS,
    FIGURES,
    Sweep,
    algorithm_overrides,
    constrained_lines,
)
from lfd_torch.experiments.runner import Unit, run_unit, unit_config


def test_a_prior_line_is_its_base_with_the_constraint() -> None:
    fig = FIGURES[7]
    line = algorithm_overrides("CSI+state-only:3", fig)
    assert line == {**algorithm_overrides("CSI", fig), "constraint": ["state-only:3"]}
    linear = algorithm_overrides("CSI-linear+state-only", fig)
    assert (linear["algo"], linear["score"], linear["csi_head"]) == ("csi", "linear", "exact")
    assert algorithm_overrides("CSI-linear", FIGURES[8])["csi_head"] == "tree"


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("SCIRL+state-only", "RCAL-family line"),
        ("CSI+bogus", "unknown name"),
        ("CSI+state-only:-1", "finite and >= 0"),
        ("CSI+state-only:nan", "finite and >= 0"),
        ("CSI++l2", "empty prior"),
        ("Nope", "unknown algorithm"),
    ],
)
def test_bad_prior_lines_are_refused(name: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        algorithm_overrides(name, FIGURES[7])


def test_constraints_flag_adds_csi_lines_and_keeps_the_paper_hash() -> None:
    args = build_parser().parse_args(["--preset", "paper-v1", "--constraints", "state-only,l2:1"])
    sweep = sweep_from_args(args)
    assert sweep.algorithms == ALGORITHMS + constrained_lines(("state-only", "l2:1"))
    # a line the preset has already is not added twice
    again = sweep_from_args(build_parser().parse_args(["--preset", "paper", "--constraints", "l2"]))
    assert again.algorithms.count("CSI+state-only") == 1 and "CSI-linear+l2" in again.algorithms
    assert constrained_lines(("state-only",)) == ("CSI+state-only", "CSI-linear+state-only")
    plain = sweep_from_args(build_parser().parse_args(["--preset", "paper-v1"]))
    assert plain.config_hash() == Sweep().config_hash()  # the first paper run's is untouched


def test_a_bad_constraints_flag_is_one_line_and_exit_2(capsys, tmp_path) -> None:
    assert main(["--constraints", "state-only:x", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_a_prior_line_equals_the_cli_run_of_its_config() -> None:
    """CSI-linear+state-only in a unit (its RCAL step fitted as a hidden line first) gives the
    T of ``fit_problem`` on the same config and data, run on its own."""
    from lfd_torch.envs import make_garnet
    from lfd_torch.experiments.runner import unit_data
    from lfd_torch.train import Evaluator, fit_problem, garnet_problem

    sweep = Sweep(
        figures=(7,),
        algorithms=("CSI-linear+state-only",),
        h_grid=(10,),
        n_garnets=1,
        n_datasets=1,
        steps=30,
    )
    unit = Unit(7, 0, 0)
    (record,) = run_unit(sweep, unit, "x")
    cfg = unit_config(sweep, unit, "CSI-linear+state-only", 10)
    assert cfg.constraint == ["state-only"] and cfg.score == "linear"
    garnet = make_garnet(2, gamma=sweep.gamma, seed=0)
    problem = garnet_problem(garnet, *unit_data(sweep, unit, garnet, 10), sweep.gamma)
    _, m = fit_problem(dataclasses.replace(cfg), problem, evaluator=Evaluator(garnet.mdp))
    assert record["T"] == pytest.approx(m["T"], abs=1e-9)


def test_a_prior_built_from_the_problem_is_a_valid_line() -> None:
    """``module:Class`` priors with ``from_problem`` are checked without a problem (it is built
    per data set in the unit)."""
    line = "CSI-linear+lfd_torch.trainers.priors:DemoStateReward:5"
    assert algorithm_overrides(line, FIGURES[7])["constraint"] == [
        "lfd_torch.trainers.priors:DemoStateReward:5"
    ]
    with pytest.raises(ValueError, match="not a RewardConstraint subclass"):
        algorithm_overrides("CSI+lfd_torch.trainers.priors:resampled_kernel", FIGURES[7])
