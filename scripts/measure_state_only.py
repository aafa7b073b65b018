"""CSI with the state-only reward prior against SCIRL on held-out Garnets, from the CLI.

Runs ``python -m lfd_torch.train --algo csi --constraint state-only[:W]`` and ``--algo scirl``
(in-process) on d=2 Garnets of the paper's setting 1 (known dynamics, L_E = 5, H_E = 50),
seeds that neither the tests nor the paper run use, and prints each run's T next to T recomputed
from the run directory alone (``mdp.npz`` and ``reward.npy``) by a dense numpy solve:

    python scripts/measure_state_only.py --garnets 9200 9201 9202 9203 9204 9205 9206 9207
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from lfd_torch import train


def reward_t(mdp_file: Path, learned: np.ndarray) -> float:
    """T of a learned reward table (``[S, A]`` or ``[S]``) re-optimised on the MDP of
    ``mdp_file``, by dense value iteration in numpy (the greedy set's uniform policy scored by a
    direct linear solve)."""
    with np.load(mdp_file, allow_pickle=False) as f:
        ns, probs, r, gamma = f["next_states"], f["probs"], f["reward"], float(f["gamma"])
    s, a, _ = ns.shape
    p = np.zeros((s, a, s))
    for i in range(s):
        for j in range(a):
            np.add.at(p[i, j], ns[i, j], probs[i, j])

    def q_star(rew: np.ndarray) -> np.ndarray:
        q = np.zeros_like(rew)
        for _ in range(20_000):
            new = rew + gamma * p @ q.max(1)
            if np.abs(new - q).max() < 1e-13 * (1 + np.abs(new).max()):
                return new
            q = new
        raise RuntimeError("value iteration did not converge")

    if learned.ndim == 1:
        learned = np.repeat(learned[:, None], a, axis=1)
    q = q_star(learned)
    best = q >= q.max(1, keepdims=True) - 1e-9 * (1 + np.abs(q).max())
    pi = best / best.sum(1, keepdims=True)
    p_pi = np.einsum("sa,sat->st", pi, p)
    v_a = np.linalg.solve(np.eye(s) - gamma * p_pi, (pi * r).sum(1))
    v_e = q_star(r).max(1)
    return float(np.abs(v_e - v_a).mean() / np.abs(v_e).mean())


def dense_t(run: Path) -> float:
    """T of the run's reward re-optimised on its Garnet, by dense value iteration in numpy."""
    return reward_t(run / "mdp.npz", np.load(run / "reward.npy", allow_pickle=False))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--garnets", nargs="+", type=int, default=list(range(9200, 9208)))
    parser.add_argument("--weight", default=None, help="state-only weight (default: the CLI's)")
    parser.add_argument("--known-dynamics", action=argparse.BooleanOptionalAction, default=True)
    args = parser.parse_args()
    prior = "state-only" if args.weight is None else f"state-only:{args.weight}"
    model = [] if args.known_dynamics else ["--no-known-dynamics"]
    rows = {"csi-state": [], "scirl": []}
    with tempfile.TemporaryDirectory() as tmp:
        for g in args.garnets:
            for name, flags in (
                ("csi-state", ["--algo", "csi", "--constraint", prior]),
                ("scirl", ["--algo", "scirl"]),
            ):
                out = Path(tmp) / f"{name}-{g}"
                argv = ["--garnet-seed", str(g), "--no-progress", "--out", str(out)]
                assert train.main([*flags, *model, *argv]) == 0
                t = json.loads((out / "metrics.json").read_text())["T"]
                rows[name].append((t, dense_t(out)))
                print(f"Garnet {g} {name}: T = {t:.4f} (dense numpy: {rows[name][-1][1]:.4f})")
    for name, pairs in rows.items():
        t = np.array(pairs)
        print(f"{name}: mean T = {t[:, 0].mean():.4f} (dense: {t[:, 1].mean():.4f}) over {len(t)}")


if __name__ == "__main__":
    main()
