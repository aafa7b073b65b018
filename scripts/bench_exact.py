"""Time the exact work of Proj, MWAL and MMP with the model: the solves, the feature expectations
and the evaluations of T, the reference (the computations before the CSR fast paths) against
this checkout's, on the workload of real sweep units.

    python scripts/bench_exact.py                    # figure-6 unit 6,0,0
    python scripts/bench_exact.py --unit 6,0,0 --unit 6,1,3 --end-to-end

Step 1 runs the unit's Proj, MWAL and MMP fits (run_unit) and records every reward the exact
solver solved (with its warm start), every policy whose mu it computed and every reward and
policy the evaluator scored. Step 2 replays that workload both ways, with one thread, and checks
that the answers agree: the same greedy policies and mu bit for bit, T to 1e-12 (the
evaluator's CSR sweeps at d >= 3 round differently from torch's). ``--end-to-end`` also
prints run_unit's seconds per algorithm (a second run in the process: the first pays imports).
"""

from __future__ import annotations

import argparse
import functools
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch

from lfd_torch import solvers, train
from lfd_torch.evaluation import normalized_error, normalized_error_of_reward
from lfd_torch.experiments.figures import Sweep
from lfd_torch.experiments.runner import Unit, run_unit
from lfd_torch.mdp import resolve_method, solve
from lfd_torch.occupancy import _adjoint_occupancy, exact_mean_feature_values
from lfd_torch.setpolicy import greedy_policy

ALGOS = ("Proj", "MWAL", "MMP")


def record(sweep: Sweep, unit: Unit) -> dict[str, list[Any]]:
    """Run the unit with the solver and evaluator wrapped; return what they were asked."""
    work: dict[str, list[Any]] = defaultdict(list)
    patched = []

    def wrap(cls: Any, name: str, log: Callable[..., None]) -> None:
        original = getattr(cls, name)

        @functools.wraps(original)
        def wrapper(self: Any, *args: Any) -> Any:
            log(self, *args)
            return original(self, *args)

        patched.append((cls, name, original))
        setattr(cls, name, wrapper)

    wrap(
        solvers.ExactSolver,
        "q",
        lambda s, r: work["solve"].append((id(s), s.mdp, r.clone(), s._last_actions)),
    )
    wrap(
        solvers.ExactSolver,
        "feature_expectations",
        lambda s, pi: work["mu"].append((s.mdp, pi.clone(), s.xi_table)),
    )
    wrap(train.Evaluator, "policy", lambda e, pi: work["eval_policy"].append((e, pi.clone())))
    wrap(train.Evaluator, "reward", lambda e, r: work["eval_reward"].append((e, r.clone())))
    try:
        run_unit(sweep, unit, sweep.config_hash())
    finally:
        for cls, name, original in patched:
            setattr(cls, name, original)
    return work


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _torch_mu(mdp: Any, pi: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """mu^pi(rho) as before the CSR loop: the torch adjoint fixed point."""
    return _adjoint_occupancy(mdp, pi, fast=False) @ torch.einsum("sa,sak->sk", pi, xi)


def _reference_t_of_reward(ev: Any, r: torch.Tensor) -> torch.Tensor:
    """T of a reward as before: the default (auto) solve, then the default evaluation."""
    pi = greedy_policy(solve(ev.mdp, r).q)
    return normalized_error(ev.mdp, pi, v_expert=ev.v_expert)


# T of a policy, evaluated by the CSR sweeps instead of torch's, agrees to rounding: this much
T_AGREEMENT = 1e-12


def _compare_t(
    items: list[Any], reference: Callable[..., Any], fast: Callable[..., Any]
) -> tuple[float, float, bool, str]:
    """Both ways' seconds over ``items`` (argument tuples), and their largest gap in T."""
    ref_t = fast_t = gap = 0.0
    for item in items:
        t, ref = timed(functools.partial(reference, *item))
        ref_t += t
        t, got = timed(functools.partial(fast, *item))
        fast_t += t
        gap = max(gap, float((ref - got).abs()))
    return ref_t, fast_t, gap <= T_AGREEMENT, f"max |dT| {gap:.1e}"


def replay(work: dict[str, list[Any]]) -> dict[str, tuple[float, float, bool, str]]:
    """``{component: (reference seconds, fast seconds, agree, how)}``: the solves and the
    feature expectations must agree bit for bit, the T values to ``T_AGREEMENT``."""
    out: dict[str, tuple[float, float, bool, str]] = {}
    # solves: each solver's chain of warm starts, the default evaluation vs fast_method's
    ref_t = fast_t = 0.0
    same = True
    for _, mdp, reward, init in work["solve"]:
        t, ref = timed(functools.partial(solve, mdp, reward, init=init))
        ref_t += t
        method = solvers.fast_method(mdp)
        t, fast = timed(functools.partial(solve, mdp, reward, init=init, method=method))
        fast_t += t
        same &= torch.equal(greedy_policy(ref.q), greedy_policy(fast.q))
    out["solve"] = (ref_t, fast_t, same, f"same greedy policies: {same}")
    # feature expectations: the torch loop (and the dense kernel each ExactSolver built) vs CSR
    ref_t = fast_t = 0.0
    same = True
    kernels: set[int] = set()
    for mdp, pi, xi in work["mu"]:
        if resolve_method(mdp) == "richardson":
            if id(xi) not in kernels:  # one ExactSolver (one fit) per xi table
                kernels.add(id(xi))
                ref_t += timed(mdp.dense_transitions)[0]
            t, ref = timed(functools.partial(_torch_mu, mdp, pi, xi))
        else:
            t, ref = timed(functools.partial(exact_mean_feature_values, mdp, pi, xi))
        ref_t += t
        t, fast = timed(functools.partial(exact_mean_feature_values, mdp, pi, xi))
        fast_t += t
        same &= torch.equal(ref, fast)
    out["mu"] = (ref_t, fast_t, same, f"same mu bit for bit: {same}")
    # T of a reward: default solve + evaluation vs the Evaluator's (fast solve, its method)
    rewards = [(ev, r.detach().cpu().to(torch.float64)) for ev, r in work["eval_reward"]]
    out["eval_reward"] = _compare_t(
        rewards,
        _reference_t_of_reward,
        lambda ev, r: normalized_error_of_reward(ev.mdp, r, v_expert=ev.v_expert, method=ev.method),
    )
    # T of a policy: torch's sweeps (auto) vs the Evaluator's method
    out["eval_policy"] = _compare_t(
        work["eval_policy"],
        lambda ev, pi: normalized_error(ev.mdp, pi, v_expert=ev.v_expert),
        lambda ev, pi: normalized_error(ev.mdp, pi, v_expert=ev.v_expert, method=ev.method),
    )
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--unit", action="append", help="FIGURE,GARNET,DATASET (default 6,0,0)")
    parser.add_argument("--end-to-end", action="store_true", help="also time run_unit")
    args = parser.parse_args()
    torch.set_num_threads(1)
    status = 0
    for text in args.unit or ["6,0,0"]:
        fig, p, q = (int(x) for x in text.split(","))
        sweep = Sweep(figures=(fig,), algorithms=ALGOS)
        unit = Unit(fig, p, q)
        work = record(sweep, unit)
        counts = {k: len(v) for k, v in work.items()}
        print(f"unit {text}: {counts}")
        total_ref = total_fast = 0.0
        for name, (ref_t, fast_t, same, how) in replay(work).items():
            total_ref, total_fast = total_ref + ref_t, total_fast + fast_t
            print(
                f"  {name:12s} reference {ref_t:7.2f} s   fast {fast_t:7.2f} s   "
                f"x{ref_t / max(fast_t, 1e-12):4.1f}   {how}"
            )
            status |= 0 if same else 1
        print(f"  {'total':12s} reference {total_ref:7.2f} s   fast {total_fast:7.2f} s")
        if args.end_to_end:
            t0 = time.perf_counter()
            records = run_unit(sweep, unit, sweep.config_hash())
            per: dict[str, float] = defaultdict(float)
            for r in records:
                per[r["algo"]] += r["seconds"]
            learners = "  ".join(f"{k} {v:.2f} s" for k, v in per.items())
            print(f"  run_unit {time.perf_counter() - t0:.2f} s; learner seconds: {learners}")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
