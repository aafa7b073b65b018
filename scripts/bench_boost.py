"""Time boosted RCAL's fits (the sweep's "RCAL", CSI's step 1) on a fixed set of sweep units.

For each figure, Garnet and H_E, the fit of the sweep's RCAL config is run once per mode, in the
same process after an untimed warm-up fit (the first fit pays the imports):

- ``fast``: the trainer as it is (hand-written gradient, scikit-learn's builder called directly);
- ``reference``: ``reference=True`` (autograd, scikit-learn's ``fit``): the code before the fast
  path, which must give the same T;
- ``lightgbm`` / ``xgboost`` / ``xgboost-hist`` (when installed): the same functional-gradient
  targets and steps, each round's tree grown by one booster of that library kept across the
  rounds (a custom gradient, hessian 1: depth 6, leaf value the mean target, no shrinkage, no
  regularisation), to see whether it is worth it. Their trees are not scikit-learn's (other
  tie-breaking, XGBoost's float32 leaves), so neither is their T.

It prints each fit's seconds (the fit's own ``seconds``, as the sweep records it) and T, then
per figure and mode the mean seconds per fit, the mean T, and whether T equals the fast mode's.

    python scripts/bench_boost.py                       # figures 7 and 6, Garnet 0, 3 H_E
    python scripts/bench_boost.py --figures 7 --garnets 1000 1001 --h 5 50 200 --modes fast
    python scripts/bench_boost.py --line RCAL+state-only --modes fast reference  # CSI+state-only

``--line`` picks the sweep line whose boosted fit is timed: ``RCAL`` (default) or an RCAL line
with reward priors, e.g. ``RCAL+state-only``, the RCAL step of ``CSI+state-only``.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from typing import Any

import numpy as np
import torch

from lfd_torch.experiments.figures import FIGURES, Sweep
from lfd_torch.experiments.runner import Unit, unit_config, unit_data
from lfd_torch.trainers.rcal import BoostedRCALTrainer

MODES = ("fast", "reference", "lightgbm", "xgboost", "xgboost-hist")


class _LibraryTree:
    """One boosting round's tree of another library's booster: its predictions, float64 ``[N]``,
    on float32 rows."""

    def __init__(self, predict: Any) -> None:
        self._predict = predict

    def predict(self, x: np.ndarray, check_input: bool = False) -> np.ndarray:
        return np.asarray(self._predict(x), dtype=np.float64)


class _LightGBMFitter:
    """Each round one more tree of one LightGBM booster on the (binned once) design, grown on
    the round's targets as a custom objective (gradient ``-target``, hessian 1): depth
    ``max_depth``, up to ``2**max_depth`` leaves, leaf value the leaf's mean target (no L2, no
    shrinkage), every row and feature."""

    def __init__(self, max_depth: int | None, seed: int | None) -> None:
        import lightgbm as lgb

        depth = 6 if max_depth is None else max_depth
        self.lgb, self.booster, self.rounds = lgb, None, 0
        self.params = {
            "objective": "none",
            "max_depth": depth,
            "num_leaves": 2**depth,
            "learning_rate": 1.0,
            "min_data_in_leaf": 1,
            "min_sum_hessian_in_leaf": 0.0,
            "min_data_in_bin": 1,
            "lambda_l2": 0.0,
            "boost_from_average": False,
            "num_threads": 1,
            "deterministic": True,
            "force_row_wise": True,
            "verbosity": -1,
            "seed": 0 if seed is None else seed,
        }

    def fit(self, x: np.ndarray, y: np.ndarray) -> _LibraryTree:
        if self.booster is None:
            data = self.lgb.Dataset(x, params=self.params, free_raw_data=False)
            self.booster = self.lgb.Booster(self.params, data)
        ones = np.ones_like(y)
        self.booster.update(fobj=lambda _p, _d: (-y, ones))
        booster, k = self.booster, self.rounds
        self.rounds += 1
        return _LibraryTree(lambda rows: booster.predict(rows, start_iteration=k, num_iteration=1))


class _XGBoostFitter:
    """Each round one more tree of one XGBoost booster (``boost`` with gradient ``-target``,
    hessian 1): depth ``max_depth``, no L2, no shrinkage, base score 0, ``tree_method``."""

    tree_method = "exact"

    def __init__(self, max_depth: int | None, seed: int | None) -> None:
        import xgboost as xgb

        self.xgb, self.booster, self.dmatrix, self.rounds = xgb, None, None, 0
        self.params = {
            "tree_method": self.tree_method,
            "max_depth": 6 if max_depth is None else max_depth,
            "eta": 1.0,
            "lambda": 0.0,
            "min_child_weight": 0.0,
            "base_score": 0.0,
            "nthread": 1,
            "seed": 0 if seed is None else seed,
        }

    def fit(self, x: np.ndarray, y: np.ndarray) -> _LibraryTree:
        xgb = self.xgb
        if self.booster is None:
            self.dmatrix = xgb.DMatrix(x, nthread=1)
            self.booster = xgb.Booster(self.params, [self.dmatrix])
        ones = np.ones(len(y), dtype=np.float32)
        k = self.rounds
        self.booster.boost(self.dmatrix, k, grad=(-y).astype(np.float32), hess=ones)
        self.rounds += 1
        booster, train, train_rows = self.booster, self.dmatrix, x

        def predict(rows: np.ndarray) -> np.ndarray:
            data = train if rows is train_rows else xgb.DMatrix(rows, nthread=1)
            return booster.predict(data, iteration_range=(k, k + 1), output_margin=True)

        return _LibraryTree(predict)


class _XGBoostHistFitter(_XGBoostFitter):
    tree_method = "hist"


class _LibraryRCAL(BoostedRCALTrainer):
    """Boosted RCAL whose trees another library fits (same gradient, same schedule)."""

    fitter_class: Any = None

    def tree_fitter(self) -> Any:
        return self.fitter_class(self.max_depth, self.seed)


def _trainer(base: BoostedRCALTrainer, mode: str) -> BoostedRCALTrainer:
    if mode == "fast":
        return base
    if mode == "reference":
        base.reference = True
        return base
    lib = {
        "lightgbm": _LightGBMFitter,
        "xgboost": _XGBoostFitter,
        "xgboost-hist": _XGBoostHistFitter,
    }[mode]
    base.__class__ = type(f"RCAL_{mode}", (_LibraryRCAL,), {"fitter_class": lib})
    return base


def _available(mode: str) -> bool:
    if mode in ("fast", "reference"):
        return True
    try:
        __import__(mode.split("-")[0])
    except ImportError:
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figures", type=int, nargs="+", default=[7, 6])
    parser.add_argument("--garnets", type=int, nargs="+", default=[0])
    parser.add_argument("--dataset", type=int, default=0)
    parser.add_argument("--h", type=int, nargs="+", default=[5, 50, 200], help="H_E values")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--line", default="RCAL", help="RCAL, or RCAL+PRIOR (default RCAL)")
    args = parser.parse_args()

    from lfd_torch.data import Batch
    from lfd_torch.envs import make_garnet
    from lfd_torch.logging import RunLogger
    from lfd_torch.train import Evaluator, garnet_problem, make_trainer

    torch.set_num_threads(args.threads)
    modes = [m for m in args.modes if _available(m)]
    for m in set(args.modes) - set(modes):
        print(f"{m}: not installed, skipped")
    sweep = Sweep(figures=tuple(args.figures), algorithms=(args.line,), h_grid=tuple(args.h))
    secs: dict[tuple[int, str], list[float]] = defaultdict(list)
    ts: dict[tuple[int, str], list[float]] = defaultdict(list)
    warm = False
    print(f"{'fig':>3} {'garnet':>6} {'H_E':>4} {'mode':>9} {'seconds':>8} {'cpu_s':>7}  T")
    for fig in args.figures:
        spec = FIGURES[fig]
        for p in args.garnets:
            unit = Unit(fig, p, args.dataset)
            garnet = make_garnet(spec.d, gamma=sweep.gamma, seed=p)
            evaluator = Evaluator(garnet.mdp)
            for h_e in args.h:
                d_e, d_ne = unit_data(sweep, unit, garnet, h_e)
                problem = garnet_problem(garnet, d_e, d_ne, sweep.gamma)
                cfg = unit_config(sweep, unit, args.line, h_e)
                for mode in (["fast"] if not warm else []) + modes:
                    trainer = make_trainer(cfg, problem, RunLogger(None))
                    batch = Batch(
                        problem.expert,
                        problem.transitions,
                        problem.n_actions,
                        problem.gamma,
                        problem.n_states,
                    )
                    model = problem.mdp if cfg.known_dynamics else None
                    trainer = _trainer(trainer, mode)
                    cpu = time.process_time()
                    result = trainer.fit(batch, mdp=model, evaluate=evaluator.policy)
                    cpu = time.process_time() - cpu
                    if not warm:  # the first fit pays the imports: not timed
                        warm = True
                        continue
                    s, t = result.metrics["seconds"], result.metrics["T"]
                    secs[fig, mode].append(s)
                    ts[fig, mode].append(t)
                    print(f"{fig:>3} {p:>6} {h_e:>4} {mode:>9} {s:8.3f} {cpu:7.3f}  {t!r}")
    print()
    print(f"{'fig':>3} {'mode':>9} {'fits':>4} {'s/fit':>7} {'mean T':>10}  T == fast's")
    for fig in args.figures:
        for mode in modes:
            s, t = secs[fig, mode], ts[fig, mode]
            if not s:
                continue
            same = "-" if mode == "fast" else str(t == ts.get((fig, "fast")))
            print(f"{fig:>3} {mode:>9} {len(s):>4} {np.mean(s):7.3f} {np.mean(t):10.6f}  {same}")


if __name__ == "__main__":
    main()
