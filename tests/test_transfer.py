"""Reward transfer on Garnets (docs/spec.md section 9): ``T_transfer`` against a dense numpy solve.

The run scores its output on a changed Garnet: the successors of another seed's Garnet, or
another discount, with the source reward. An IL policy is used as it is; an IRL reward is
re-optimised exactly on the target. The checks rebuild ``T'`` from the run directory's files
alone (``mdp_transfer.npz``, ``policy.npy``, ``reward.npy``) with dense linear algebra.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lfd_torch import train
from lfd_torch.envs import make_garnet
from tests.dense_solver import criterion as _t
from tests.dense_solver import dense as _dense
from tests.dense_solver import greedy as _greedy
from tests.dense_solver import q_star as _q_star

FAST = [
    "--steps",
    "30",
    "--no-progress",
    "--expert-horizon",
    "20",
    "--nonexpert-trajectories",
    "50",
]


@pytest.mark.parametrize(
    "flags",
    [
        ["--algo", "rcal"],
        ["--algo", "classif", "--no-known-dynamics"],
        ["--algo", "tree"],
        ["--algo", "scirl"],
        ["--algo", "csi"],
        ["--algo", "csi", "--no-known-dynamics"],
        ["--algo", "mmp", "--solver-iterations", "3"],
        ["--algo", "proj", "--solver-iterations", "3", "--no-known-dynamics"],
        ["--algo", "mwal", "--solver-iterations", "3"],
    ],
    ids=lambda f: "-".join(x.lstrip("-") for x in f if x not in ("--solver-iterations", "3")),
)
@pytest.mark.parametrize("change", ["seed", "gamma"])
def test_t_transfer_equals_a_dense_recomputation(flags, change, tmp_path: Path) -> None:
    out = tmp_path / "run"
    extra = ["--transfer-seed", "10000"] if change == "seed" else ["--transfer-gamma", "0.99"]
    assert train.main([*FAST, *flags, *extra, "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    p, r, gamma = _dense(out / "mdp_transfer.npz")
    source = make_garnet(2, seed=0)
    # the target: another seed's successors (or the same ones), the source reward, its gamma
    np.testing.assert_array_equal(r, source.mdp.reward.numpy())
    with np.load(out / "mdp_transfer.npz", allow_pickle=False) as f:
        ns = f["next_states"]
    if change == "seed":
        np.testing.assert_array_equal(ns, make_garnet(2, seed=10000).mdp.next_states.numpy())
        assert gamma == 0.9
    else:
        np.testing.assert_array_equal(ns, source.mdp.next_states.numpy())
        assert gamma == 0.99
    algo = flags[flags.index("--algo") + 1]
    # the rule by the learner's family (docs/spec.md section 9), not by what the run wrote
    assert (out / "reward.npy").exists() is (algo in ("scirl", "csi", "mmp", "proj", "mwal"))
    if (out / "reward.npy").exists():  # IRL: the learned reward re-optimised on the target
        learned = np.load(out / "reward.npy", allow_pickle=False)
        if learned.ndim == 1:
            learned = np.repeat(learned[:, None], r.shape[1], axis=1)
        pi = _greedy(_q_star(p, learned, gamma))
    else:  # IL: the policy as it is
        pi = np.load(out / "policy.npy", allow_pickle=False)
    assert metrics["T_transfer"] == pytest.approx(_t(p, r, gamma, pi), abs=1e-8)


def test_transfer_needs_a_garnet(tmp_path: Path, capsys) -> None:
    rc = train.main(["--env", "CartPole-v1", "--demos", "x.npz", "--transfer-seed", "3"])
    err = capsys.readouterr().err
    assert rc == 2 and "has no model to change" in err and len(err.strip().splitlines()) == 1
    rc = train.main([*FAST, "--transfer-gamma", "1.0", "--out", str(tmp_path / "r")])
    assert rc == 2 and "must be in [0, 1)" in capsys.readouterr().err


@pytest.mark.integration
def test_a_transfer_sweep_scores_every_output_on_both_targets() -> None:
    """``--figure transfer`` (docs/spec.md section 9): each record's ``T_transfer`` (Garnet
    p + 10,000's successors) and ``T_gamma`` (discount 0.99) equal a dense recomputation from the
    same learner fitted alone on the unit's data, its reward re-optimised on the target (IRL) or
    its policy used as it is (IL); ``T`` is the figure's, as without transfer."""
    from lfd_torch.experiments import Sweep
    from lfd_torch.experiments.runner import Unit, run_unit, unit_config, unit_data
    from lfd_torch.experiments.transfer import is_irl

    base = Sweep(
        figures=(7, 8),
        algorithms=("Classif", "Tree", "RCAL", "RCAL-linear", "CSI", "SCIRL", "Proj", "MWAL"),
        h_grid=(5,),
        n_garnets=1,
        n_datasets=1,
        steps=20,
        boost_steps=5,
        solver_iterations=3,
    )
    sweep = Sweep(**{**base.to_json(), "transfer": True})
    assert sweep.config_hash() != base.config_hash()
    assert "transfer" not in base.to_json()  # sweeps without it keep their hash
    garnet = make_garnet(2, gamma=0.9, seed=0)
    targets = {
        "T_transfer": garnet.transferred(seed=10000),
        "T_gamma": garnet.transferred(gamma=0.99),
    }
    dense = {}
    for key, target in targets.items():
        p = np.zeros((garnet.n_states, garnet.n_actions, garnet.n_states))
        ns, probs = target.mdp.next_states.numpy(), target.mdp.probs.numpy()
        for i in range(garnet.n_states):
            for j in range(garnet.n_actions):
                np.add.at(p[i, j], ns[i, j], probs[i, j])
        dense[key] = (p, target.mdp.reward.numpy(), float(target.mdp.gamma))
    for figure in (7, 8):
        unit = Unit(figure, 0, 0)
        plain = run_unit(base, unit, "x")
        rows = run_unit(sweep, unit, "x")
        assert [(r["algo"], r["T"]) for r in rows] == [(r["algo"], r["T"]) for r in plain]
        problem = train.garnet_problem(garnet, *unit_data(sweep, unit, garnet, 5), 0.9)
        for row in rows:
            result, _ = train.fit_problem(unit_config(sweep, unit, row["algo"], 5), problem)
            # the rule by the line's family (docs/spec.md section 9), not by the fit's output
            assert (result.reward is not None) is is_irl(row["algo"]), row["algo"]
            for key, (p, r, gamma) in dense.items():
                if result.reward is not None:  # IRL: re-optimised on the target
                    learned = result.reward.numpy().astype(np.float64)
                    pi = _greedy(_q_star(p, learned, gamma))
                else:  # IL: as it is
                    pi = result.policy.numpy().astype(np.float64)
                want = _t(p, r, gamma, pi)
                assert row[key] == pytest.approx(want, abs=1e-6), (figure, row["algo"], key)
