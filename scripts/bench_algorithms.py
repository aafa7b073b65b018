"""Time and score every learner on Garnets (a benchmark, not a test).

For each setting (known / unknown dynamics), each Garnet p = 0..n-1 (data seed p) and each
algorithm, one run of ``lfd_torch.train.fit_problem`` with the CLI's defaults plus the flags given
here; the table reports the mean over Garnets of T (the paper's criterion: of the policy for IL, of
the exactly re-optimised reward for IRL), of T_policy / T_mixture where they exist, and of the
seconds per run (training only: the Garnet, the data and the evaluation are outside the timer).
The uniform random policy's T is the reference row.

    python scripts/bench_algorithms.py --n-garnets 10 --expert-horizon 50
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch

from lfd_torch.atomic import atomic_write_text
from lfd_torch.data import uniform_policy
from lfd_torch.evaluation import normalized_error
from lfd_torch.train import ALGOS, Evaluator, TrainConfig, fit_problem, make_problem


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", default=",".join(ALGOS), help="comma-separated learners")
    parser.add_argument("--settings", default="known,unknown", help="known and/or unknown")
    parser.add_argument("--n-garnets", type=int, default=10)
    parser.add_argument("--d", type=int, default=2, help="Garnet dimension")
    parser.add_argument("--expert-horizon", type=int, default=50)
    parser.add_argument("--features", default="tabular", choices=("tabular", "rbf"))
    parser.add_argument("--score", default="linear", choices=("linear", "boosted", "mlp"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", default=None, help="also write the rows here (atomically)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    algos = [a for a in args.algos.split(",") if a]
    rows = []
    print(
        f"# lfd_torch learners: d={args.d}, H_E={args.expert_horizon}, {args.n_garnets} Garnets,"
        f" basis {args.features}, score {args.score}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads\n"
    )
    print("| setting | algorithm | T | T_policy / T_mixture | seconds per run |")
    print("|---|---|---|---|---|")
    for setting in args.settings.split(","):
        base = TrainConfig(
            n_dims=args.d,
            expert_horizon=args.expert_horizon,
            features=args.features,
            score=args.score,
            known_dynamics=setting == "known",
            no_progress=True,
        )
        acc: dict[str, list[tuple[float, float, float]]] = {a: [] for a in ["uniform", *algos]}
        for p in range(args.n_garnets):
            problem = make_problem(dataclasses.replace(base, garnet_seed=p, seed=p))
            evaluator = Evaluator(problem.mdp)
            t_u = float(normalized_error(problem.mdp, uniform_policy(problem.n_states, 5)))
            acc["uniform"].append((t_u, float("nan"), 0.0))
            for algo in algos:
                cfg = dataclasses.replace(base, algo=algo, garnet_seed=p, seed=p)
                start = time.perf_counter()
                _, m = fit_problem(cfg, problem, evaluator=evaluator)
                seconds = m.get("seconds", time.perf_counter() - start)
                second = m.get("T_policy", m.get("T_mixture", float("nan")))
                acc[algo].append((m["T"], second, seconds))
        for algo, values in acc.items():
            a = np.array(values)
            second = "" if np.isnan(a[:, 1]).all() else f"{np.nanmean(a[:, 1]):.3f}"
            row = {
                "setting": setting,
                "algo": algo,
                "T": a[:, 0].mean(),
                "T_second": None if not second else float(second),
                "seconds": a[:, 2].mean(),
            }
            rows.append(row)
            secs = "" if algo == "uniform" else f"{row['seconds']:.3f}"
            print(f"| {setting} | {algo} | {row['T']:.3f} | {second} | {secs} |", flush=True)
    if args.json:
        atomic_write_text(args.json, json.dumps({"args": vars(args), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
