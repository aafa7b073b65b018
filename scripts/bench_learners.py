"""Learners one fit at a time against fit_many, on one sweep unit's H_E grid.

For each figure given, Garnet 0 and data set 0 of ``--preset paper-v1``: each learner over the
six H_E values (default: Classif, linear RCAL from the Classif fits, as in a sweep, and SCIRL),
once by ``lfd_torch.train.fit_problem`` per problem and once by ``lfd_torch.train.fit_problems``
(one batched program for the gradient learners, lockstep for Proj, MWAL and MMP); prints the
learner seconds of the six fits each way and the largest T gap.

    python scripts/bench_learners.py 7 8 6
    python scripts/bench_learners.py 7 9 6 --algorithms Proj MWAL MMP
"""

from __future__ import annotations

import argparse

import torch

from lfd_torch.envs import make_garnet
from lfd_torch.experiments.figures import FIGURES, Sweep
from lfd_torch.experiments.runner import Unit, unit_config, unit_data
from lfd_torch.train import Evaluator, fit_problem, fit_problems, garnet_problem


def main(figures: list[int], algorithms: list[str]) -> None:
    torch.set_num_threads(1)
    for fig in figures:
        sweep, unit = Sweep(figures=(fig,)), Unit(fig, 0, 0)
        garnet = make_garnet(FIGURES[fig].d, gamma=sweep.gamma, seed=0)
        evaluator = Evaluator(garnet.mdp)
        problems = [
            garnet_problem(garnet, *unit_data(sweep, unit, garnet, h), sweep.gamma)
            for h in sweep.h_grid
        ]
        tiny = unit_config(Sweep(figures=(fig,), steps=2), unit, "Classif", 5)
        fit_problem(tiny, problems[0], evaluator=evaluator)  # warm-up: imports, caches
        n = len(problems)
        for name in algorithms:
            cfgs = [unit_config(sweep, unit, name, h) for h in sweep.h_grid]
            warm: list = [None] * n
            if name == "RCAL-linear":  # the Classif fits it starts from, outside the timing
                classif = [unit_config(sweep, unit, "Classif", h) for h in sweep.h_grid]
                warm = [r for r, _ in fit_problems(classif, problems, [evaluator] * n)]
            one = [
                fit_problem(c, p, evaluator=evaluator, step1=w)[1]
                for c, p, w in zip(cfgs, problems, warm, strict=True)
            ]
            many = [m for _, m in fit_problems(cfgs, problems, [evaluator] * n, warm)]
            s1 = sum(m["seconds"] for m in one)
            s2 = sum(m["seconds"] for m in many)
            gap = max(abs(a["T"] - b["T"]) for a, b in zip(one, many, strict=True))
            print(
                f"fig {fig} {name:12s} one by one {s1:6.2f} s  batched {s2:6.2f} s  "
                f"x{s1 / s2:5.1f}  max|dT| {gap:.1e}"
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("figures", nargs="*", type=int, default=[7, 8, 6])
    parser.add_argument(
        "--algorithms", nargs="+", default=["Classif", "RCAL-linear", "SCIRL"], metavar="NAME"
    )
    args = parser.parse_args()
    main(args.figures, args.algorithms)
