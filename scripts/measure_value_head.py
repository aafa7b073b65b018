"""CSI's value head against SCIRL and CSI's J*Q, on the source Garnet (T) and on a new one (T').

Runs the CLI in-process (``python -m lfd_torch.train``) on d=2 Garnets of the paper's setting 1
(L_E = 5, H_E = 50, gamma 0.9, linear tabular score) with ``--transfer-seed G + 10000`` (SPEC
section 9):

- ``scirl``: ``--algo scirl``;
- ``csi-state``: ``--algo csi --constraint state-only`` (J*Q with the model; without it, the
  CLI's default head, ridge);
- ``csi-state-value``: the same with ``--csi-head value``, ``R(s) = max_a Q(s, a)``;
- ``csi-value``: ``--algo csi --csi-head value``, no prior;
- ``counts``: no learning, the number of visits of each state in D_E as the reward (a baseline
  for what "reward where the expert goes" alone is worth).

Every T and T' of a run is printed next to its recomputation from the run directory alone
(``mdp.npz``, ``mdp_transfer.npz``, ``reward.npy``) by dense value iteration in numpy, with the
correlation over states of the reward's state part (``mean_a R``) with R_E. The table gives
mean ± std over Garnets and, against SCIRL, the paired mean difference with its 95%
Garnet-bootstrap interval and the number of Garnets where the learner is lower:

    python scripts/measure_value_head.py --garnets $(seq 9500 9515)
    python scripts/measure_value_head.py --garnets $(seq 9500 9515) --no-known-dynamics
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from measure_state_only import reward_t as dense_t  # scripts/ is the script's sys.path[0]

from lfd_torch import train
from lfd_torch.config import parse_config

RUNS: dict[str, list[str]] = {
    "scirl": ["--algo", "scirl"],
    "csi-state": ["--algo", "csi", "--constraint", "state-only"],
    "csi-state-value": ["--algo", "csi", "--constraint", "state-only", "--csi-head", "value"],
    "csi-value": ["--algo", "csi", "--csi-head", "value"],
}


def corr_with_true(mdp_file: Path, learned: np.ndarray) -> float:
    """Correlation over states of ``mean_a learned`` with the true reward's state part."""
    with np.load(mdp_file, allow_pickle=False) as f:
        r_e = f["reward"].mean(-1)
    state = learned.mean(-1) if learned.ndim == 2 else learned
    return float(np.corrcoef(state, r_e)[0, 1])


def bootstrap(d: np.ndarray, n: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95% interval of the mean of ``d`` over Garnets resampled with replacement."""
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(n, len(d)))].mean(1)
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--garnets", nargs="+", type=int, default=list(range(9500, 9516)))
    parser.add_argument("--known-dynamics", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--json", type=Path, default=None, help="write every number here")
    args = parser.parse_args()
    model = [] if args.known_dynamics else ["--no-known-dynamics"]
    rows: dict[str, list[tuple[float, float, float]]] = {}
    worst = 0.0  # the largest gap between the CLI's numbers and the dense recomputation
    with tempfile.TemporaryDirectory() as tmp:
        for g in args.garnets:
            common = ["--n-dims", "2", "--garnet-seed", str(g), "--score", "linear"]
            common += ["--transfer-seed", str(g + 10_000), "--no-progress", *model]
            for name, flags in RUNS.items():
                out = Path(tmp) / f"{name}-{g}"
                assert train.main([*flags, *common, "--out", str(out)]) == 0
                m = json.loads((out / "metrics.json").read_text())
                reward = np.load(out / "reward.npy", allow_pickle=False)
                dense = dense_t(out / "mdp.npz", reward), dense_t(out / "mdp_transfer.npz", reward)
                worst = max(worst, abs(m["T"] - dense[0]), abs(m["T_transfer"] - dense[1]))
                corr = corr_with_true(out / "mdp.npz", reward)
                rows.setdefault(name, []).append((m["T"], m["T_transfer"], corr))
                print(
                    f"Garnet {g} {name}: T {m['T']:.4f} (dense {dense[0]:.4f}), "
                    f"T' {m['T_transfer']:.4f} (dense {dense[1]:.4f}), corr(R, R_E) {corr:+.2f}",
                    flush=True,
                )
                if name == "scirl":  # the same D_E as every run of this Garnet
                    expert = train.make_problem(parse_config([*flags, *common])).expert
                    counts = np.bincount(expert.states.numpy(), minlength=reward.shape[0])
                    counts = counts.astype(np.float64)
                    t = dense_t(out / "mdp.npz", counts)
                    t2 = dense_t(out / "mdp_transfer.npz", counts)
                    corr = corr_with_true(out / "mdp.npz", counts)
                    rows.setdefault("counts", []).append((t, t2, corr))
                    print(f"Garnet {g} counts: T {t:.4f}, T' {t2:.4f}", flush=True)

    setting = "known dynamics" if args.known_dynamics else "without the model"
    print(f"\n{len(args.garnets)} Garnets {args.garnets[0]}..{args.garnets[-1]}, {setting}")
    print(f"largest |CLI - dense numpy| over every T and T': {worst:.2e}")
    base = np.array(rows["scirl"])
    print(
        "learner | T mean ± std | T' mean ± std | T - T(SCIRL) [95%] | T' - T'(SCIRL) [95%] "
        "| corr(R, R_E)"
    )
    for name, pairs in rows.items():
        v = np.array(pairs)
        cells = [f"{v[:, k].mean():.3f} ± {v[:, k].std():.3f}" for k in (0, 1)]
        for k in (0, 1):
            d = v[:, k] - base[:, k]
            lo, hi = bootstrap(d)
            cells.append(f"{d.mean():+.3f} [{lo:+.3f}, {hi:+.3f}] lower on {(d < 0).sum()}")
        cells.append(f"{v[:, 2].mean():+.2f}")
        print(f"{name} | " + " | ".join(cells))
    if args.json is not None:
        payload = {"garnets": args.garnets, "known_dynamics": args.known_dynamics, "rows": rows}
        args.json.write_text(json.dumps(payload, indent=1))


if __name__ == "__main__":
    main()
