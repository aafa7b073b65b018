"""Why CSI's state-only J*Q transfers worse than SCIRL's reward (docs/reward_priors.md).

Runs the CLI in-process (``python -m lfd_torch.train``) on d=2 Garnets of the paper's setting 1
(known dynamics, tabular, L_E = 5, H_E = 50, gamma 0.9) with ``--transfer-seed G + 10000`` (the
spec's protocol), for SCIRL, MMP, Classif, CSI without a prior, CSI with the state-only prior
and each candidate prior of :mod:`lfd_torch.trainers.priors`. From the CSI runs' reward tables it
also scores, re-optimised exactly on the source (T) and on the target (T'), the post-hoc heads:
the state-only projection ``mean_a J*Q`` and the shaping-aware split ``J*Q ~ g + gamma P h - h``
(least squares, and with an L1 on g). Prints one line per Garnet and run, then the table
(mean, std over Garnets, min-max) and paired differences against SCIRL:

    python scripts/investigate_transfer.py --garnets 9300 9301 9302 9303 9304 9305 9306 9307
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from lfd_torch import train
from lfd_torch.envs import load_mdp_npz
from lfd_torch.evaluation import (
    greedy_policy_of_reward,
    normalized_error,
    normalized_error_of_reward,
)
from lfd_torch.mdp import TabularMDP, solve
from lfd_torch.trainers.priors import shaping_split, state_projection

PRIORS = "lfd_torch.trainers.priors"
RUNS: dict[str, list[str]] = {
    "scirl": ["--algo", "scirl"],
    "mmp": ["--algo", "mmp"],
    "classif": ["--algo", "classif"],
    "csi": ["--algo", "csi"],
    "csi+state": ["--algo", "csi", "--constraint", "state-only:10"],
    "csi+state:100": ["--algo", "csi", "--constraint", "state-only:100"],
    "csi+state+l1": ["--algo", "csi", "--constraint", "state-only:10", "--constraint", "l1:1"],
    "csi+state+demo": [
        "--algo",
        "csi",
        "--constraint",
        "state-only:10",
        "--constraint",
        f"{PRIORS}:DemoStateReward:10",
    ],
    "csi+state+2dyn": [
        "--algo",
        "csi",
        "--constraint",
        "state-only:10",
        "--constraint",
        f"{PRIORS}:TwoDynamicsReward:10",
    ],
    "csi+state+demo:1": [
        "--algo",
        "csi",
        "--constraint",
        "state-only:10",
        "--constraint",
        f"{PRIORS}:DemoStateReward:1",
    ],
    "csi+state+2dyn:1": [
        "--algo",
        "csi",
        "--constraint",
        "state-only:10",
        "--constraint",
        f"{PRIORS}:TwoDynamicsReward:1",
    ],
}
HEADS = {"mean": "state-mean head", "ls": "LS shaping split", "l1": "L1 shaping split"}


def as_table(reward: np.ndarray, n_actions: int) -> torch.Tensor:
    r = torch.as_tensor(reward, dtype=torch.float64)
    return r[:, None].expand(-1, n_actions).clone() if r.dim() == 1 else r


def score_reward(src: TabularMDP, dst: TabularMDP, reward: np.ndarray) -> tuple[float, float]:
    r = as_table(reward, src.n_actions)
    return float(normalized_error_of_reward(src, r)), float(normalized_error_of_reward(dst, r))


def diagnostics(src: TabularMDP, dst: TabularMDP, reward: np.ndarray) -> dict[str, float]:
    """How much of the reward is action-dependent, how it matches R_E, and whether its optimal
    policy on the target copies the source expert's actions or the target expert's."""
    r = as_table(reward, src.n_actions)
    state = r.mean(-1)
    r_e = src.reward[:, 0]
    pi_src = solve(src).policy.argmax(-1)
    pi_dst = solve(dst).policy.argmax(-1)
    greedy = greedy_policy_of_reward(dst, r)  # uniform over the greedy set on the target
    return {
        "action_part": float((r - state[:, None]).abs().mean() / r.abs().mean().clamp_min(1e-12)),
        "corr_RE": float(np.corrcoef(state.numpy(), r_e.numpy())[0, 1]),
        "copies_source": float(greedy[torch.arange(len(pi_src)), pi_src].mean()),
        "follows_target": float(greedy[torch.arange(len(pi_dst)), pi_dst].mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--garnets", nargs="+", type=int, default=list(range(9300, 9308)))
    parser.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    parser.add_argument("--l1-alpha", type=float, default=0.1, help="L1 split's relative weight")
    parser.add_argument("--json", type=Path, default=None, help="write every number here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows: dict[str, dict[str, list[float]]] = {}

    def add(name: str, g: int, values: dict[str, float]) -> None:
        for k, v in values.items():
            rows.setdefault(name, {}).setdefault(k, []).append(v)
        shown = " ".join(f"{k}={v:.3f}" for k, v in values.items())
        print(f"Garnet {g} {name}: {shown}", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        for g in args.garnets:
            for name in args.runs:
                out = Path(tmp) / f"{name}-{g}"
                argv = ["--n-dims", "2", "--garnet-seed", str(g), "--score", "linear"]
                argv += ["--transfer-seed", str(g + 10_000), "--no-progress", "--out", str(out)]
                assert train.main([*RUNS[name], *argv]) == 0
                m = json.loads((out / "metrics.json").read_text())
                values = {"T": m["T"], "T'": m["T_transfer"]}
                src, _ = load_mdp_npz(out / "mdp.npz")
                dst, _ = load_mdp_npz(out / "mdp_transfer.npz")
                if name == "scirl":  # the expert's own policy used as it is on the target
                    pi_e = solve(src).policy.to(torch.float64)
                    add("pi_E as is", g, {"T": 0.0, "T'": float(normalized_error(dst, pi_e))})
                reward_file = out / "reward.npy"
                if reward_file.exists():
                    reward = np.load(reward_file, allow_pickle=False)
                    values.update(diagnostics(src, dst, reward))
                add(name, g, values)
                if name.startswith("csi"):
                    heads = {
                        "mean": state_projection(reward),
                        "ls": shaping_split(src, reward),
                        "l1": shaping_split(src, reward, alpha=args.l1_alpha),
                    }
                    for key, head in heads.items():
                        t, t2 = score_reward(src, dst, head)
                        add(f"{name} {HEADS[key]}", g, {"T": t, "T'": t2})

    span = f"{args.garnets[0]}..{args.garnets[-1]}"
    print(f"\n{len(args.garnets)} Garnets {span}: mean ± std [min, max]")
    for name, cols in rows.items():
        cells = []
        for k in ("T", "T'"):
            v = np.array(cols[k])
            cells.append(f"{k} {v.mean():.3f} ± {v.std():.3f} [{v.min():.3f}, {v.max():.3f}]")
        extra = " ".join(f"{k}={np.mean(v):.2f}" for k, v in cols.items() if k not in ("T", "T'"))
        print(f"{name:34s} {' | '.join(cells)} {extra}")
    if "scirl" in rows:
        base = np.array(rows["scirl"]["T'"])
        print("\npaired T' - T'(SCIRL): mean ± std, Garnets where lower")
        for name, cols in rows.items():
            d = np.array(cols["T'"]) - base
            print(f"{name:34s} {d.mean():+.3f} ± {d.std():.3f}  {int((d < 0).sum())}/{len(d)}")
    if args.json is not None:
        args.json.write_text(json.dumps({"garnets": args.garnets, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
