"""Why MWAL scores near the random policy on the RBF basis (figure 9), and what would change it.

MWAL's weights start uniform and, with the paper's 10 iterations, stay close to it. On the
tabular basis a uniform ``w`` gives a constant reward, so only what MWAL learns decides the
policy; on the (unnormalised) RBF basis of SPEC section 3 it gives ``R0 = mean_j psi_j``, a
reward of its own (larger in the interior of the grid than at its edges) that has nothing to do
with R_E and outweighs the learned part. This script measures that:

1. over ``--n-garnets`` d=2 Garnets: T of the uniform policy, T of ``R0`` and, from a sweep's
   records, figure 9's MWAL and Proj (mean over H_E and data sets), with the correlation of
   MWAL's per-Garnet T with T(R0);
2. on ``--variants`` figure-9 problems (data set 0, ``--h-e``): MWAL's T with the SPEC's RBF
   basis and with the same RBFs normalised to sum to 1 in every state (``psi_j / sum_j psi_j``,
   still in [0, 1], a uniform ``w`` then gives a constant reward), 10 iterations.

    python scripts/diagnose_mwal_rbf.py --records docs/figures/paper-v1/results.jsonl.gz
"""

from __future__ import annotations

import argparse
import gzip
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lfd_torch.data import uniform_policy
from lfd_torch.envs import make_garnet
from lfd_torch.experiments.figures import Sweep
from lfd_torch.experiments.runner import Unit, unit_data
from lfd_torch.features import RBFFeatures, StateFeatures
from lfd_torch.train import Evaluator, garnet_problem
from lfd_torch.trainers import Batch, MWALTrainer


class _Table(StateFeatures):
    """A fixed ``[S, k]`` feature table (here: the normalised RBFs)."""

    def __init__(self, table: Tensor) -> None:
        super().__init__()
        self.register_buffer("table", table)
        self.n_states, self.dim = table.shape

    def forward(self, states: Tensor) -> Tensor:
        return self.table[states.long()]


def _records(path: Path, figure: int, n_garnets: int) -> dict[tuple[str, int], list[float]]:
    opener = gzip.open if path.suffix == ".gz" else open
    out: dict[tuple[str, int], list[float]] = defaultdict(list)
    with opener(path, "rt") as f:
        for line in f:
            r = json.loads(line)
            if r["figure"] == figure and r["garnet"] < n_garnets:
                out[(r["algo"], r["garnet"])].append(r["T"])
    return out


def _state_reward(values: Tensor, n_actions: int) -> Tensor:
    return values[:, None].expand(-1, n_actions).contiguous()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=Path, help="a sweep's results.jsonl(.gz) with figure 9")
    parser.add_argument("--n-garnets", type=int, default=20)
    parser.add_argument("--variants", type=int, default=4, help="problems for the basis variants")
    parser.add_argument("--h-e", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(1)
    sweep = Sweep()  # the paper preset's data settings (L_E 5, L_NE 200, H_NE 5, gamma 0.9)

    t_uniform, t_r0 = [], []
    for p in range(args.n_garnets):
        g = make_garnet(2, gamma=sweep.gamma, seed=p)
        ev = Evaluator(g.mdp)
        psi = RBFFeatures(g.coords).all_states()
        t_uniform.append(ev.policy(uniform_policy(g.n_states, g.n_actions))["T"])
        t_r0.append(ev.reward(_state_reward(psi.mean(1), g.n_actions)))
    print(
        f"{args.n_garnets} d=2 Garnets, mean T: uniform policy {np.mean(t_uniform):.3f}, "
        f"reward R0 = mean_j psi_j {np.mean(t_r0):.3f}"
    )
    if args.records is not None:
        rec = _records(args.records, 9, args.n_garnets)
        mwal = np.array([np.mean(rec[("MWAL", p)]) for p in range(args.n_garnets)])
        proj = np.array([np.mean(rec[("Proj", p)]) for p in range(args.n_garnets)])
        print(
            f"records ({args.records}), figure 9: MWAL {mwal.mean():.3f}, Proj {proj.mean():.3f}; "
            f"corr(MWAL, T(R0)) over Garnets {np.corrcoef(mwal, t_r0)[0, 1]:.2f}, "
            f"corr(MWAL, T(uniform)) {np.corrcoef(mwal, t_uniform)[0, 1]:.2f}"
        )

    rows: dict[str, list[float]] = defaultdict(list)
    for p in range(args.variants):
        g = make_garnet(2, gamma=sweep.gamma, seed=p)
        ev = Evaluator(g.mdp)
        d_e, d_ne = unit_data(sweep, Unit(9, p, 0), g, args.h_e)
        prob = garnet_problem(g, d_e, d_ne, sweep.gamma)
        batch = Batch(prob.expert, prob.transitions, g.n_actions, sweep.gamma, g.n_states)
        rbf = RBFFeatures(g.coords)
        psi = rbf.all_states()
        for name, feats in (
            ("RBF (SPEC)", rbf),
            ("RBF / sum_j RBF", _Table(psi / psi.sum(1, keepdim=True))),
        ):
            trainer = MWALTrainer(features=feats, n_iterations=10, progress=False)
            rows[name].append(ev.reward(trainer.fit(batch, mdp=g.mdp).reward))
    print(
        f"MWAL, 10 iterations, figure-9 problems (Garnets 0-{args.variants - 1}, data set 0, "
        f"H_E {args.h_e}), mean T:"
    )
    for name, values in rows.items():
        print(f"  {name:16s} {np.mean(values):.3f}  ({' '.join(f'{v:.3f}' for v in values)})")


if __name__ == "__main__":
    main()
