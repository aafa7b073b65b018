"""Benchmark lfd_torch's exact MDP solver against pymdptoolbox on Garnets (a benchmark, not a test).

Run it as ``python scripts/bench_solvers.py`` (see ``--help``). One run prints the environment
(torch version, thread count, CPU) and one markdown table with:

1. ``lfd_torch.mdp.solve`` on ``N`` Garnets of dimension ``d`` (default 100 Garnets, d = 3, i.e.
   S = 1,000 states, A = 5, B = 5) in ONE batched call (``TabularMDP.stack``): total wall time, time
   per Garnet, and the max Bellman residual ``max |T* Q - Q|`` over the batch. The same ``N``
   solves one Garnet at a time in a Python loop (unbatched) are timed too, for an honest
   per-MDP comparison.
2. The same ``N`` problems solved by pymdptoolbox's ``mdptoolbox.mdp.PolicyIteration(P, R,
   discount)`` (dense: ``P`` is an ``[A, S, S]`` array built from ``dense_transitions()``, ``R`` is
   ``[S, A]``). Only the ``.run()`` calls are timed; building ``P`` and the constructor (which
   checks ``P`` and does one Bellman sweep) happen outside the timer and are reported apart.
   Agreement is checked three ways: ``max |V_toolbox - max_a Q*|``, the Bellman residual of
   ``R + gamma P V_toolbox`` under lfd_torch's operator, and the value of the toolbox's policy
   (evaluated exactly by lfd_torch) against ``V*``. The ratio reported is
   ``(toolbox time per Garnet) / (lfd_torch time per Garnet)``, for the batched and the
   unbatched lfd_torch timings.
3. ``solve`` on one d = 4 Garnet (10,000 states) and one d = 5 Garnet (100,000 states): wall
   time and residual. Above 256 states ``policy_evaluation`` iterates over the sparse
   ``[S, A, B]`` successor table (Richardson for gamma <= 0.95, GMRES above), so no dense
   ``S x S`` object is built (at d = 5 it would take 80 GB); the table reports that solver
   path and the process's peak RSS as evidence.

Targets: lfd_torch >= 10x faster than pymdptoolbox per Garnet (batched, d = 3), and the d = 5
solve under 30 s on 2 cores (``--threads 2``, the default).

Timing: ``time.perf_counter``; with ``--repeats k`` every timing is the best (minimum) of ``k``
runs. Garnets are built before any timer starts (``make_garnet`` itself calls ``solve`` for the
expert policy, so building the d = 5 Garnet takes about as long as one d = 5 solve). One small
untimed warm-up solve runs first. ``--threads`` sets ``torch.set_num_threads`` and, through
threadpoolctl when it is installed, the BLAS/OpenMP pools numpy uses, so pymdptoolbox gets the
same number of cores.

pymdptoolbox notes (4.0b3, checked with numpy 2.4 / scipy 1.17): the default ``eval_type=0``
("matrix": a dense ``numpy.linalg.solve`` of ``(I - gamma P_pi) V = R_pi`` per iteration) works
and is exact, so it is what is timed. Internally it forms ``scipy.sparse.eye(S) - gamma * P_pi``,
which yields an ``np.matrix``; ``V`` and ``policy`` come back as tuples. Its initial policy is
greedy for ``R`` (lfd_torch starts from action 0), and it switches action on any strict argmax
change (no tie tolerance), so iteration counts differ slightly. If ``eval_type=0`` ever raises
on a newer numpy/scipy, the script falls back to ``eval_type=1`` (iterative evaluation, only
accurate to about 1e-4) and says so in the table. Warnings it emits are counted and reported.
If pymdptoolbox is not installed (``pip install -e ".[bench]"``) section 2 is skipped and the
lfd_torch parts still run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lfd_torch.atomic import atomic_write_text
from lfd_torch.envs import Garnet, make_garnet
from lfd_torch.mdp import (
    TabularMDP,
    bellman_residual,
    policy_evaluation,
    resolve_method,
    solve,
)

try:  # a dependency of scikit-learn, so normally present
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    threadpool_limits = None

try:
    import mdptoolbox.mdp as tb_mdp
except ImportError:  # pragma: no cover
    tb_mdp = None

# Skip the dense toolbox run when its [A, S, S] kernel would exceed this (e.g. --d 4: 4 GB).
_TOOLBOX_MAX_BYTES = 2 * 1024**3

TARGET_SPEEDUP = 10.0
TARGET_D5_SECONDS = 30.0


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def timed(fn: Callable[[], Any], repeats: int) -> tuple[float, list[float], Any]:
    """Best-of-``repeats`` wall time of ``fn()`` (``perf_counter``), all times, last result."""
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), times, out


def peak_rss_mib() -> float | None:
    try:
        import resource
    except ImportError:  # pragma: no cover (not on Unix)
        return None
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / 1024 if sys.platform != "darwin" else kib / 1024**2


def solver_path(mdp: TabularMDP) -> str:
    """The evaluation path ``solve`` takes (``auto``), as the library resolves it."""
    method = resolve_method(mdp)
    if method == "dense":
        return "dense LU (S <= 256)"
    return f"{method} over the sparse [S,A,B] table; no S x S object"


def cpu_info() -> str:
    name = platform.processor() or ""
    if not name:
        try:  # platform.processor() is often empty on Linux
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
    return f"{name or 'unknown CPU'}, os.cpu_count()={os.cpu_count()}"


def build_garnets(n: int, d: int) -> list[Garnet]:
    return [make_garnet(d, seed=seed) for seed in range(n)]


# --------------------------------------------------------------------------- sections
def bench_lfd(garnets: list[Garnet], repeats: int) -> dict[str, Any]:
    n = len(garnets)
    batch = TabularMDP.stack([g.mdp for g in garnets])
    solve(garnets[0].mdp)  # warm-up, untimed
    t_batch, times_batch, sol = timed(lambda: solve(batch), repeats)
    residual = float(bellman_residual(batch, sol.q).max())
    expert_q = torch.stack([g.expert_q for g in garnets])
    vs_expert = float((sol.q - expert_q).abs().max())

    def loop() -> list[Any]:
        return [solve(g.mdp) for g in garnets]

    t_loop, times_loop, sols = timed(loop, repeats)
    residual_loop = max(
        float(bellman_residual(g.mdp, s.q)) for g, s in zip(garnets, sols, strict=True)
    )
    return {
        "n": n,
        "n_states": batch.n_states,
        "batched_total_s": t_batch,
        "batched_per_mdp_s": t_batch / n,
        "batched_times_s": times_batch,
        "batched_iterations": sol.iterations,
        "batched_max_residual": residual,
        "batched_max_abs_diff_vs_expert_q": vs_expert,
        "loop_total_s": t_loop,
        "loop_per_mdp_s": t_loop / n,
        "loop_times_s": times_loop,
        "loop_max_residual": residual_loop,
        "q_star": sol.q,  # dropped before JSON
    }


def bench_toolbox(garnets: list[Garnet], q_star: torch.Tensor, repeats: int) -> dict[str, Any]:
    eval_type: int = 0
    totals = [0.0] * repeats
    setup_s = 0.0
    v_diff = 0.0
    tb_residual = 0.0
    policy_gap = 0.0
    iters: list[int] = []
    fallback_error: str | None = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for i, g in enumerate(garnets):
            mdp = g.mdp
            t0 = time.perf_counter()
            p = mdp.dense_transitions().permute(1, 0, 2).contiguous().numpy()  # [A, S, S]
            r = mdp.reward.numpy()  # [S, A]
            gamma = float(mdp.gamma)
            setup_s += time.perf_counter() - t0
            for k in range(repeats):
                t0 = time.perf_counter()
                pi = tb_mdp.PolicyIteration(p, r, gamma, eval_type=eval_type)
                setup_s += time.perf_counter() - t0
                t0 = time.perf_counter()
                try:
                    pi.run()
                except Exception as exc:  # noqa: BLE001 - report and fall back once
                    if eval_type != 0 or i or k:
                        raise
                    fallback_error = f"{type(exc).__name__}: {exc}"
                    log(f"pymdptoolbox eval_type=0 failed ({fallback_error}); using eval_type=1")
                    eval_type = 1
                    pi = tb_mdp.PolicyIteration(p, r, gamma, eval_type=eval_type)
                    t0 = time.perf_counter()
                    pi.run()
                totals[k] += time.perf_counter() - t0
            del p
            v_tb = torch.as_tensor(np.asarray(pi.V, dtype=np.float64).reshape(-1))
            v_star = q_star[i].amax(-1)
            v_diff = max(v_diff, float((v_tb - v_star).abs().max()))
            q_tb = mdp.reward + mdp.gamma * mdp.expect(v_tb)
            tb_residual = max(tb_residual, float(bellman_residual(mdp, q_tb)))
            act = torch.as_tensor(np.asarray(pi.policy, dtype=np.int64).reshape(-1))
            one_hot = torch.nn.functional.one_hot(act, mdp.n_actions).to(torch.float64)
            v_pol = policy_evaluation(mdp, one_hot)
            policy_gap = max(policy_gap, float((v_star - v_pol).abs().max()))
            iters.append(int(pi.iter))
    messages = sorted({f"{w.category.__name__}: {w.message}" for w in caught})
    n = len(garnets)
    best = min(totals)
    return {
        "eval_type": eval_type,
        "fallback_error": fallback_error,
        "total_s": best,
        "per_mdp_s": best / n,
        "totals_s": totals,
        "setup_s_untimed": setup_s,
        "max_abs_v_diff": v_diff,
        "max_residual": tb_residual,
        "max_policy_value_gap": policy_gap,
        "iterations_median": statistics.median(iters),
        "iterations_max": max(iters),
        "n_warnings": len(caught),
        "warnings": messages,
    }


def bench_large(d: int, repeats: int) -> dict[str, Any]:
    log(f"building the d={d} Garnet (make_garnet also solves it once for the expert)...")
    t0 = time.perf_counter()
    g = make_garnet(d, seed=0)
    build_s = time.perf_counter() - t0
    log(f"  built in {build_s:.2f} s; timing solve...")
    t, times, sol = timed(lambda: solve(g.mdp), repeats)
    return {
        "d": d,
        "n_states": g.n_states,
        "build_s_untimed": build_s,
        "solve_s": t,
        "solve_times_s": times,
        "iterations": sol.iterations,
        "max_residual": float(bellman_residual(g.mdp, sol.q)),
        "solver_path": solver_path(g.mdp),
        "peak_rss_mib": peak_rss_mib(),
    }


# --------------------------------------------------------------------------- output
def fmt_s(x: float) -> str:
    return f"{x:.3f}" if x >= 0.1 else f"{x:.4f}"


def fmt_ms(x: float) -> str:
    return f"{1e3 * x:.2f}"


def render(results: dict[str, Any]) -> str:
    env = results["env"]
    lines = [
        "# lfd_torch solver benchmark",
        "",
        f"- torch {env['torch']}, numpy {env['numpy']}, pymdptoolbox {env['pymdptoolbox']}",
        f"- threads: torch.get_num_threads()={env['torch_threads']}, "
        f"BLAS limit={env['blas_threads']}",
        f"- CPU: {env['cpu']}; Python {env['python']}, {env['platform']}",
        f"- repeats: {env['repeats']} (times are best of repeats)",
        "",
        "| # | measurement | S | N | total (s) | per MDP (ms) | accuracy | notes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    lfd = results.get("lfd")
    if lfd:
        n, s = lfd["n"], lfd["n_states"]
        lines.append(
            f"| 1 | lfd_torch `solve`, one batched call | {s} | {n} | "
            f"{fmt_s(lfd['batched_total_s'])} | {fmt_ms(lfd['batched_per_mdp_s'])} | "
            f"residual {lfd['batched_max_residual']:.2e} | "
            f"{lfd['batched_iterations']} PI sweeps; max abs(Q - expert_q) "
            f"{lfd['batched_max_abs_diff_vs_expert_q']:.1e} |"
        )
        lines.append(
            f"| 2a | lfd_torch `solve`, one at a time (loop) | {s} | {n} | "
            f"{fmt_s(lfd['loop_total_s'])} | {fmt_ms(lfd['loop_per_mdp_s'])} | "
            f"residual {lfd['loop_max_residual']:.2e} | unbatched |"
        )
    tb = results.get("toolbox")
    if tb and "skipped" not in tb:
        note = f"eval_type={tb['eval_type']}; PI iters median {tb['iterations_median']:g}"
        note += f", max {tb['iterations_max']}; setup {tb['setup_s_untimed']:.2f} s untimed"
        if tb["fallback_error"]:
            note += f"; eval_type=0 failed: {tb['fallback_error']}"
        if tb["n_warnings"]:
            note += f"; {tb['n_warnings']} warnings"
        lines.append(
            f"| 2b | pymdptoolbox `PolicyIteration.run()` (dense) | {lfd['n_states']} | "
            f"{lfd['n']} | {fmt_s(tb['total_s'])} | {fmt_ms(tb['per_mdp_s'])} | "
            f"max abs(V - max_a Q*) {tb['max_abs_v_diff']:.1e}; residual {tb['max_residual']:.1e}; "
            f"policy value gap {tb['max_policy_value_gap']:.1e} | {note} |"
        )
        ratios = results["ratios"]
        lines.append(
            f"| 2c | speed-up: toolbox / lfd_torch per MDP | | | | | | "
            f"batched **{ratios['batched']:.1f}x**, unbatched {ratios['unbatched']:.1f}x "
            f"(target >= {TARGET_SPEEDUP:g}x batched: "
            f"{'met' if ratios['batched'] >= TARGET_SPEEDUP else 'NOT met'}) |"
        )
    elif tb:
        lines.append(f"| 2 | pymdptoolbox | | | | | | skipped: {tb['skipped']} |")
    for row in results.get("large", []):
        note = row["solver_path"] + f"; {row['iterations']} PI sweeps"
        if row["peak_rss_mib"] is not None:
            note += f"; peak RSS {row['peak_rss_mib']:.0f} MiB"
        if row["d"] == 5:
            ok = row["solve_s"] < TARGET_D5_SECONDS
            note += f"; target < {TARGET_D5_SECONDS:g} s: {'met' if ok else 'NOT met'}"
        lines.append(
            f"| 3 | lfd_torch `solve`, d={row['d']} | {row['n_states']} | 1 | "
            f"{fmt_s(row['solve_s'])} | {fmt_ms(row['solve_s'])} | "
            f"residual {row['max_residual']:.2e} | {note} |"
        )
    if results.get("large_skipped"):
        lines.append("| 3 | lfd_torch `solve`, d=4 / d=5 | | | | | | skipped (--skip-large) |")
    if tb and tb.get("warnings"):
        lines += ["", "pymdptoolbox warnings (unique):"]
        lines += [f"- {m}" for m in tb["warnings"]]
    return "\n".join(lines)


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")


# --------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Benchmark lfd_torch.mdp.solve against pymdptoolbox on Garnets."
    )
    parser.add_argument("--n-garnets", type=int, default=100, help="Garnets in sections 1-2")
    parser.add_argument("--d", type=int, default=3, help="Garnet dimension in sections 1-2")
    parser.add_argument("--repeats", type=int, default=1, help="timings are best of this many")
    parser.add_argument("--skip-large", action="store_true", help="skip the d=4 / d=5 solves")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (and BLAS)")
    parser.add_argument("--json", type=Path, default=None, help="write results here (atomic)")
    args = parser.parse_args(argv)
    for name in ("n_garnets", "d", "repeats", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if threadpool_limits is not None:
        threadpool_limits(limits=args.threads)  # numpy's BLAS (pymdptoolbox) and OpenMP
    torch.set_num_threads(args.threads)

    tb_version = "not installed"
    if tb_mdp is not None:
        from importlib.metadata import PackageNotFoundError, version

        try:
            tb_version = version("pymdptoolbox")
        except PackageNotFoundError:  # pragma: no cover
            tb_version = "unknown"
    results: dict[str, Any] = {
        "env": {
            "torch": torch.__version__,
            "numpy": np.__version__,
            "pymdptoolbox": tb_version,
            "torch_threads": torch.get_num_threads(),
            "blas_threads": args.threads if threadpool_limits is not None else "unset",
            "cpu": cpu_info(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "repeats": args.repeats,
            "n_garnets": args.n_garnets,
            "d": args.d,
        }
    }

    log(f"building {args.n_garnets} Garnets with d={args.d} (untimed)...")
    garnets = build_garnets(args.n_garnets, args.d)
    log("timing lfd_torch solve (batched, then one at a time)...")
    lfd = bench_lfd(garnets, args.repeats)
    q_star = lfd.pop("q_star")
    results["lfd"] = lfd

    if tb_mdp is None:
        msg = 'pymdptoolbox is not installed; run `pip install -e ".[bench]"` to compare'
        log(msg)
        results["toolbox"] = {"skipped": msg}
    else:
        s, a = garnets[0].n_states, garnets[0].n_actions
        dense_bytes = a * s * s * 8
        if dense_bytes > _TOOLBOX_MAX_BYTES:
            msg = f"dense P would take {dense_bytes / 1024**3:.1f} GiB (S={s}); use --d 3"
            log(f"skipping pymdptoolbox: {msg}")
            results["toolbox"] = {"skipped": msg}
        else:
            log(f"timing pymdptoolbox PolicyIteration on {len(garnets)} Garnets...")
            tb = bench_toolbox(garnets, q_star, args.repeats)
            results["toolbox"] = tb
            results["ratios"] = {
                "batched": tb["per_mdp_s"] / lfd["batched_per_mdp_s"],
                "unbatched": tb["per_mdp_s"] / lfd["loop_per_mdp_s"],
            }
    del garnets, q_star

    if args.skip_large:
        results["large_skipped"] = True
    else:
        results["large"] = [bench_large(d, args.repeats) for d in (4, 5)]

    print(render(results), flush=True)
    if args.json is not None:
        write_json_atomic(args.json, results)
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
