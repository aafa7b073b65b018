"""How much one demonstration episode teaches: each episode alone, learned by lfd and classifiers.

For each of the first ``--episodes`` episodes of a demonstration file, the episode alone, with
every ``--every``-th step kept (what ``--demo-episodes 1 --demo-every M`` keeps of episode 0),
is learned by

* ``rcal``, ``classif``: ``lfd_torch.train`` in-process, at its default flags (``--score mlp``;
  RCAL's D_NE is sampled from the env as ``--env`` runs do), with ``--lfd-flags`` appended;
* six scikit-learn classifiers of the state to the expert's action, on the same transitions:
  ``logreg`` (logistic regression, C = 10), ``linsvm`` (linear SVM, C = 100), ``rbfsvm`` (RBF
  SVM, C = 10), ``1nn`` and ``3nn`` (nearest neighbours), the first four and the neighbours on
  standardised states, and ``forest`` (100 trees, ``random_state = --seed``);

and every policy is scored by ``lfd_torch.train.rollout_returns`` on the held-out reset seeds of
``lfd_torch.train`` (``1_000_000 + --seed`` and up, ``--eval-episodes`` of them). It answers
"is a bad result from one episode the learner's or the episode's?": where no learner of any
family does well from an episode, the episode does not pin the expert's policy down.

    python scripts/probe_episodes.py --task CartPole-v1 --demos docs/experts/CartPole-v1.npz \
        --episodes 10 --every 20 --out docs/benchmarks/episodes/cartpole-1in20

``--demos`` is an ``.npz`` of lfd_torch Transitions or a local Minari dataset (id or path), as
for ``python -m lfd_torch.train``, on a task with vector observations and discrete actions. It
writes ``{out}/episodes.jsonl.gz`` (one JSON line per episode and method, with the SHA-256 of
the transitions as ``bench_gym.py`` computes it, the returns, the train accuracy and the
command) and then ``{out}/episodes.md`` (mean returns, one row per episode), each atomically.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lfd_torch import train
from lfd_torch.atomic import atomic_write_text
from lfd_torch.data import DataError, Transitions

sys.path.insert(0, str(Path(__file__).resolve().parent))
# the benchmark's hash of the same data, its guarded lfd config and its records file
from bench_gym import BenchError, lfd_config, transitions_hash, write_records  # noqa: E402

LFD_METHODS = ("rcal", "classif")
SKLEARN_METHODS = ("logreg", "linsvm", "rbfsvm", "1nn", "3nn", "forest")
METHODS = (*LFD_METHODS, *SKLEARN_METHODS)
MIN_TRANSITIONS = 3  # 3nn's neighbours


class ProbeError(Exception):
    """Bad input: one line, exit code 2."""


def classifier(name: str, seed: int) -> Any:
    """An unfitted scikit-learn estimator of the state to the action."""
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    if name == "forest":
        return RandomForestClassifier(100, random_state=seed)
    model = {
        "logreg": lambda: LogisticRegression(C=10.0, max_iter=10_000),
        "linsvm": lambda: SVC(kernel="linear", C=100.0),
        "rbfsvm": lambda: SVC(C=10.0),
        "1nn": lambda: KNeighborsClassifier(1),
        "3nn": lambda: KNeighborsClassifier(3),
    }[name]()
    return make_pipeline(StandardScaler(), model)


def fit_classifier(
    name: str, seed: int, data: Transitions
) -> tuple[Callable[[np.ndarray], np.ndarray], float]:
    """``predict`` of ``name`` fitted on ``data``'s (state, action) pairs (a constant when the
    expert took one action only, which scikit-learn's classifiers refuse), and its accuracy on
    them."""
    x = data.states.cpu().numpy().reshape(len(data), -1)
    y = data.actions.cpu().numpy()
    predict: Callable[[np.ndarray], np.ndarray]
    if len(np.unique(y)) < 2:
        predict = lambda s: np.full(len(s), y[0])  # noqa: E731
    else:
        predict = classifier(name, seed).fit(x, y).predict
    return predict, float((predict(x) == y).mean())


def load_episodes(args: argparse.Namespace, cfg: Any) -> list[tuple[int, Transitions]]:
    """The first ``--episodes`` episodes of ``--demos`` (by trajectory id), each whole, checked
    against the spaces of ``cfg``'s env as ``lfd_torch.train`` checks them."""
    import gymnasium as gym

    try:
        env = train.make_env(cfg)
    except train.UsageError as err:  # lfd's --env is the probe's --task
        raise ProbeError(str(err).replace("--env", "--task", 1)) from None
    obs, act = env.observation_space, env.action_space
    env.close()
    if not isinstance(obs, gym.spaces.Box) or not isinstance(act, gym.spaces.Discrete):
        raise ProbeError(
            f"--task {args.task}: the probe needs vector observations and discrete "
            f"actions, the task has {obs} and {act}"
        )
    data = train.load_demos(str(args.demos), None, int(act.n), int(np.prod(obs.shape)))
    ids = np.unique(data.trajectory_ids.cpu().numpy())
    if len(ids) < args.episodes:
        raise ProbeError(
            f"--episodes {args.episodes}: --demos {args.demos} holds {len(ids)} episodes"
        )
    episodes = [(int(e), data.select(data.trajectory_ids == int(e))) for e in ids[: args.episodes]]
    for e, one in episodes:
        kept = len(one.subsample(args.every))
        if kept < MIN_TRANSITIONS:
            raise ProbeError(
                f"episode {e} of --demos keeps {kept} transitions at --every {args.every}; the "
                f"probe needs {MIN_TRANSITIONS} (lower --every)"
            )
    return episodes


def probe_episode(
    args: argparse.Namespace, episode: Transitions, demos: Path, episode_id: int
) -> list[dict[str, Any]]:
    """Every method of ``args.methods`` on one episode: one record each."""
    episode.save(demos)
    base = lfd_config(args.task, str(demos), "classif", args.seed, args, args.every)
    problem = train.make_problem(base)  # the transitions and the env every method gets
    expert, env = problem.expert, problem.env
    start = int(env.action_space.start)
    seed = train.eval_seed(base)
    data_sha256 = transitions_hash(expert)
    rows = []
    for method in args.methods:
        if method in LFD_METHODS:
            cfg = lfd_config(args.task, str(demos), method, args.seed, args, args.every)
            own = problem if method == "classif" else train.make_problem(cfg)
            _, metrics = train.fit_problem(cfg, own)
            returns = np.asarray(metrics["eval_returns"], dtype=np.float64)
            accuracy = float(metrics["train_accuracy"])
            seen = transitions_hash(own.expert)
            if own is not problem:
                own.env.close()
        else:
            predict, accuracy = fit_classifier(method, args.seed, expert)
            returns = train.rollout_returns(
                env,
                lambda obs, f=predict: (
                    start + int(f(np.asarray(obs, dtype=np.float32).reshape(1, -1))[0])
                ),
                args.eval_episodes,
                seed,
            )
            seen = data_sha256
        rows.append({
            "task": args.task, "episode": episode_id, "every": args.every, "method": method,
            "seed": args.seed, "eval_seed": seed, "n_transitions": len(expert),
            "data_sha256": data_sha256, "seen_sha256": seen,
            "returns": [float(r) for r in returns], "return_mean": float(returns.mean()),
            "train_accuracy": accuracy, "lfd_flags": args.lfd_flags, "command": args.command,
            "threshold": args.threshold,
        })  # fmt: skip
        print(
            f"episode {episode_id} {method}: return {returns.mean():.1f}, "
            f"train accuracy {accuracy:.2f}",
            flush=True,
        )
    env.close()
    return rows


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The table of ``rows`` (one probe's records, which hold its command and threshold)."""
    command, threshold = rows[0]["command"], rows[0]["threshold"]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    episodes = sorted({r["episode"] for r in rows})
    cell = {(r["episode"], r["method"]): r for r in rows}
    r0 = rows[0]
    lines = [
        f"# One episode at a time: {r0['task']}, one step in {r0['every']} kept",
        "",
        f"Produced by `{command}`. Mean return over {len(r0['returns'])} held-out episodes "
        f"(reset seeds {r0['eval_seed']} and up); in brackets the train accuracy on the "
        f"episode's {r0['n_transitions']} or so transitions.",
        "",
        "| episode | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for e in episodes:
        cells = []
        for m in methods:
            r = cell.get((e, m))
            cells.append("" if r is None else f"{r['return_mean']:.1f} ({r['train_accuracy']:.2f})")
        lines.append(f"| {e} | " + " | ".join(cells) + " |")
    if threshold is not None:
        counts = [
            sum(cell[(e, m)]["return_mean"] >= threshold for e in episodes if (e, m) in cell)
            for m in methods
        ]
        lines.append(f"| at or above {threshold:g} | " + " | ".join(map(str, counts)) + " |")
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--task", required=True, help="Gymnasium id, e.g. CartPole-v1")
    p.add_argument("--demos", required=True, help="an lfd_torch .npz, or a local Minari dataset")
    p.add_argument("--episodes", type=int, default=10, help="the first N episodes (default 10)")
    p.add_argument("--every", type=int, default=1, help="keep every M-th step (default 1)")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="count the episodes whose mean return is at least this, per method",
    )
    p.add_argument("--lfd-flags", default="", help="flags appended to lfd's (one string)")
    p.add_argument("--out", type=Path, required=True)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.command = "python scripts/probe_episodes.py " + shlex.join(
        sys.argv[1:] if argv is None else argv
    )
    try:
        if args.episodes < 1 or args.every < 1 or args.eval_episodes < 1:
            raise ProbeError("--episodes, --every and --eval-episodes must be at least 1")
        # --lfd-flags checked before any work: the base config (the probe's transitions and
        # env) and each lfd learner's
        base = lfd_config(args.task, "demos.npz", "classif", args.seed, args, args.every)
        for method in set(args.methods) & set(LFD_METHODS):
            lfd_config(args.task, "demos.npz", method, args.seed, args, args.every)
        episodes = load_episodes(args, base)
        rows: list[dict[str, Any]] = []
        with tempfile.TemporaryDirectory() as tmp:
            for k, (e, one) in enumerate(episodes):
                demos = Path(tmp) / f"episode{k}.npz"
                try:
                    rows += probe_episode(args, one, demos, e)
                except (train.UsageError, DataError, BenchError) as err:  # name the user's file
                    raise ProbeError(
                        f"episode {e} of --demos {args.demos}: "
                        + str(err).replace(os.fspath(demos), "(the episode)")
                    ) from None
    except (ProbeError, train.UsageError, DataError, BenchError) as err:
        print(f"probe_episodes.py: error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    write_records(args.out / "episodes.jsonl.gz", rows)
    atomic_write_text(args.out / "episodes.md", markdown(rows))
    print(f"wrote {args.out / 'episodes.jsonl.gz'} and {args.out / 'episodes.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
