"""Boosted RCAL's tree depth: how T moves with it, on Garnets outside the paper run's.

Boosted RCAL (the figures' RCAL and CSI's step 1) fits at every step a regression tree of depth
``--boost-depth`` (default 6, this project's choice: SPEC section 7 is silent) to the pointwise
subgradient over the boosting points: all ``S x A`` pairs when the model is known, 500 at d=2
and 5,000 at d=3. A depth-6 tree has at most 64 leaves, fine for 500 points and coarse for
5,000. This script fits the figure's RCAL on each (Garnet, H_E) with every depth of
``--depths``, next to the figure's Classif (RCAL's warm start), and prints mean T and seconds.

The Garnets are seeds ``--first-garnet ...`` (default 100 on: the paper run uses 0-99, so a
depth chosen here is not tuned on the Garnets it is evaluated on), data set 0, the sweep's data
seeds and settings otherwise (``lfd_torch.experiments.runner.unit_data``).

    python scripts/diagnose_boost_depth.py --figure 6 --n-garnets 4
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

import numpy as np
import torch

from lfd_torch.envs import make_garnet
from lfd_torch.experiments.figures import FIGURES, Sweep
from lfd_torch.experiments.runner import Unit, unit_config, unit_data
from lfd_torch.train import Evaluator, fit_problem, garnet_problem


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x.strip())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--figure", type=int, default=6, choices=sorted(FIGURES))
    p.add_argument("--depths", type=_ints, default=(6, 8, 10, 12))
    p.add_argument("--h-grid", type=_ints, default=(5, 200))
    p.add_argument("--n-garnets", type=int, default=4)
    p.add_argument("--first-garnet", type=int, default=100)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    sweep, fig = Sweep(), FIGURES[args.figure]
    print(
        f"figure {args.figure} (d={fig.d}, known dynamics {fig.known_dynamics}, {fig.basis}), "
        f"Garnets {args.first_garnet}-{args.first_garnet + args.n_garnets - 1}, data set 0, "
        f"{sweep.boost_steps} boosting rounds a phase; mean T (mean learner seconds)"
    )
    print("| H_E | Classif | " + " | ".join(f"RCAL depth {d}" for d in args.depths) + " |")
    print("|---" * (2 + len(args.depths)) + "|")
    for h_e in args.h_grid:
        t: dict[object, list[float]] = {k: [] for k in ("Classif", *args.depths)}
        secs: dict[object, list[float]] = {k: [] for k in ("Classif", *args.depths)}
        for garnet_seed in range(args.first_garnet, args.first_garnet + args.n_garnets):
            garnet = make_garnet(fig.d, gamma=sweep.gamma, seed=garnet_seed)
            evaluator = Evaluator(garnet.mdp)
            unit = Unit(args.figure, garnet_seed, 0)
            d_e, d_ne = unit_data(sweep, unit, garnet, h_e)
            problem = garnet_problem(garnet, d_e, d_ne, sweep.gamma)
            # the sweep's own configs, the depth changed through the sweep
            runs: list[tuple[object, Any]] = [("Classif", unit_config(sweep, unit, "Classif", h_e))]
            for depth in args.depths:
                deeper = dataclasses.replace(sweep, boost_depth=depth)
                runs.append((depth, unit_config(deeper, unit, "RCAL", h_e)))
            for key, cfg in runs:
                start = time.perf_counter()
                _, metrics = fit_problem(cfg, problem, evaluator=evaluator)
                secs[key].append(time.perf_counter() - start)
                t[key].append(metrics["T"])
        cells = [f"{np.mean(t[k]):.3f} ({np.mean(secs[k]):.2f} s)" for k in t]
        print(f"| {h_e} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
