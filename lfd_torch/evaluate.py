"""Score a trained run's greedy policy again: ``python -m lfd_torch.evaluate RUN``.

The policy comes back from the run directory (:func:`lfd_torch.runs.load_policy`) and is rolled
out as ``python -m lfd_torch.train`` scored it: by default on the run's env, its evaluation
seeds and its number of episodes, so the numbers are those of the run's ``metrics.json``.
``--episodes`` and ``--eval-seed`` score it on more or other episodes, ``--env-kwargs`` on the
env made with ``gym.make`` arguments laid over the run's own. ``--json FILE`` writes the result
(atomically).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from typing import Any

from lfd_torch import train
from lfd_torch.atomic import atomic_write_text
from lfd_torch.runs import load_config, load_policy

__all__ = ["evaluate", "main"]


def evaluate(
    run: str,
    episodes: int | None = None,
    eval_seed: int | None = None,
    env_kwargs: str | None = None,
) -> dict[str, Any]:
    """``return_mean``, ``return_std``, ``random_return_mean``, the expert's return and the
    normalised score where known, and the per-episode ``eval_returns`` of the run's greedy
    policy; ``None`` arguments keep the run's own settings. ``env_kwargs`` (a JSON object) is
    laid over the run's own ``--env-kwargs``; on an env so changed the expert's return, and so
    the normalised score, is not known and left out."""
    cfg = load_config(run)
    changes: dict[str, Any] = {
        "eval_seed": train.eval_seed(cfg) if eval_seed is None else eval_seed
    }
    if changes["eval_seed"] < 0:
        raise train.UsageError(f"--eval-seed {changes['eval_seed']}: must be >= 0")
    if episodes is not None:
        if episodes < 1:
            raise train.UsageError(f"--episodes {episodes}: must be >= 1")
        changes["eval_episodes"] = episodes
    own = train._json_object(cfg.env_kwargs, "the run's --env-kwargs")
    kwargs = {**own, **train._json_object(env_kwargs or "", "--env-kwargs")}
    changed = kwargs != own
    if changed:
        changes["env_kwargs"] = json.dumps(kwargs, sort_keys=True)
    cfg = dataclasses.replace(cfg, **changes)
    env = train.make_env(cfg)
    metrics, returns = train.score_policy(cfg, env, load_policy(run, env))
    if changed:  # the reference returns are the task's, not this env's
        metrics.pop("normalized_score", None)
        metrics.pop("expert_return_mean", None)
    return {
        **metrics,
        "eval_returns": returns.tolist(),
        "eval_episodes": cfg.eval_episodes,
        "eval_seed": cfg.eval_seed,
        "env": cfg.env,
        "env_kwargs": kwargs,
        "run": str(run),
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m lfd_torch.evaluate",
        description=(__doc__ or "").splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("run", help="a run directory of python -m lfd_torch.train")
    parser.add_argument("--episodes", type=int, help="rollouts (default: the run's)")
    parser.add_argument(
        "--eval-seed", type=int, help="reset seed of the first episode (default: the run's)"
    )
    parser.add_argument(
        "--env-kwargs",
        help="JSON keyword arguments of gym.make laid over the run's own (the normalised score is "
        "then left out: the expert's return is the unchanged task's)",
    )
    parser.add_argument("--json", metavar="FILE", help="also write the result there, as JSON")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        result = evaluate(args.run, args.episodes, args.eval_seed, args.env_kwargs)
    except (train.UsageError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    line = f"{args.run}: return={result['return_mean']:.3f}±{result['return_std']:.3f}"
    if "normalized_score" in result:
        line += f" | normalized_score={result['normalized_score']:.3f}"
    line += f" | {result['eval_episodes']} episodes from reset seed {result['eval_seed']}"
    if result["env_kwargs"]:
        line += f" | env kwargs {json.dumps(result['env_kwargs'], sort_keys=True)}"
    if args.json:
        try:
            atomic_write_text(args.json, json.dumps(result, indent=2, sort_keys=True) + "\n")
        except OSError as err:
            print(f"error: --json {args.json}: {err.strerror or err}", file=sys.stderr)
            return 2
    print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
