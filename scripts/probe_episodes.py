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

It writes ``{out}/episodes.jsonl.gz`` (one JSON line per episode and method, with the
transitions' SHA-256 as ``bench_gym.py`` computes it, the returns, the train accuracy and the
command) and ``{out}/episodes.md`` (returns,
one row per episode), both atomically, with the command in the table's header.
"""

from __future__ import annotations

import argparse
import gzip
import io
import json
import shlex
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lfd_torch import train
from lfd_torch.atomic import atomic_write_bytes, atomic_write_text
from lfd_torch.data import DataError, Transitions

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_gym import transitions_hash  # noqa: E402  (the benchmark's hash of the same data)

LFD_METHODS = ("rcal", "classif")
SKLEARN_METHODS = ("logreg", "linsvm", "rbfsvm", "1nn", "3nn", "forest")
METHODS = (*LFD_METHODS, *SKLEARN_METHODS)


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


def lfd_config(args: argparse.Namespace, demos: Path, method: str) -> Any:
    argv = [
        "--env", args.task, "--demos", str(demos), "--demo-every", str(args.every),
        "--algo", method, "--score", "mlp", "--seed", str(args.seed), "--no-progress",
        "--eval-episodes", str(args.eval_episodes), *shlex.split(args.lfd_flags),
    ]  # fmt: skip
    cfg = train.parse_config(argv)
    train.check_config(cfg)
    return cfg


def fit_classifier(name: str, seed: int, data: Transitions) -> Callable[[np.ndarray], np.ndarray]:
    """``predict`` of ``name`` fitted on ``data``'s (state, action) pairs (a constant when the
    expert took one action only, which scikit-learn's classifiers refuse)."""
    x = data.states.cpu().numpy().reshape(len(data), -1)
    y = data.actions.cpu().numpy()
    if len(np.unique(y)) < 2:
        return lambda s: np.full(len(s), y[0])
    predict: Callable[[np.ndarray], np.ndarray] = classifier(name, seed).fit(x, y).predict
    return predict


def probe_episode(
    args: argparse.Namespace, episode: Transitions, demos: Path, episode_id: int
) -> list[dict[str, Any]]:
    """Every method of ``args.methods`` on one episode: one record each."""
    episode.save(demos)
    base = lfd_config(args, demos, "classif")
    problem = train.make_problem(base)  # the transitions and the env every method gets
    expert, env = problem.expert, problem.env
    seed = train.eval_seed(base)
    rows = []
    for method in args.methods:
        if method in LFD_METHODS:
            cfg = lfd_config(args, demos, method)
            own = train.make_problem(cfg)
            if transitions_hash(own.expert) != transitions_hash(expert):
                raise AssertionError("lfd drew other expert transitions than the probe's")
            _, metrics = train.fit_problem(cfg, own)
            own.env.close()
            returns = np.asarray(metrics["eval_returns"], dtype=np.float64)
            accuracy = float(metrics["train_accuracy"])
        else:
            predict = fit_classifier(method, args.seed, expert)
            x = expert.states.cpu().numpy().reshape(len(expert), -1)
            accuracy = float((predict(x) == expert.actions.cpu().numpy()).mean())
            returns = train.rollout_returns(
                env,
                lambda obs, f=predict: int(f(np.asarray(obs, dtype=np.float32).reshape(1, -1))[0]),
                args.eval_episodes,
                seed,
            )
        rows.append({
            "task": args.task, "episode": episode_id, "every": args.every, "method": method,
            "seed": args.seed, "eval_seed": seed, "n_transitions": len(expert),
            "data_sha256": transitions_hash(expert), "returns": [float(r) for r in returns],
            "return_mean": float(returns.mean()), "train_accuracy": accuracy,
            "lfd_flags": args.lfd_flags, "command": args.command, "threshold": args.threshold,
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
        f"# One episode at a time: {r0['task']}, every {r0['every']}th step kept",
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
            cells.append("" if r is None else f"{r['return_mean']:.0f} ({r['train_accuracy']:.2f})")
        lines.append(f"| {e} | " + " | ".join(cells) + " |")
    if threshold is not None:
        counts = [
            sum(cell[(e, m)]["return_mean"] >= threshold for e in episodes if (e, m) in cell)
            for m in methods
        ]
        lines.append(f"| at or above {threshold:g} | " + " | ".join(map(str, counts)) + " |")
    return "\n".join(lines) + "\n"


def write_records(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0) as gz:
        for r in rows:
            gz.write((json.dumps(r, sort_keys=True) + "\n").encode())
    atomic_write_bytes(path, buf.getvalue())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True, help="Gymnasium id, e.g. CartPole-v1")
    p.add_argument("--demos", type=Path, required=True, help="an lfd_torch .npz of episodes")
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
    args.command = "python scripts/probe_episodes.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    try:
        if args.episodes < 1 or args.every < 1 or args.eval_episodes < 1:
            raise ProbeError("--episodes, --every and --eval-episodes must be at least 1")
        try:
            data = Transitions.load(args.demos)
        except (DataError, OSError) as err:
            raise ProbeError(f"--demos {str(args.demos)!r}: {err}") from None
        ids = np.unique(data.trajectory_ids.cpu().numpy())
        if len(ids) < args.episodes:
            raise ProbeError(
                f"--episodes {args.episodes}: {str(args.demos)!r} holds {len(ids)} episodes"
            )
        rows: list[dict[str, Any]] = []
        with tempfile.TemporaryDirectory() as tmp:
            for k, e in enumerate(ids[: args.episodes]):
                one = data.select(data.trajectory_ids == int(e))
                rows += probe_episode(args, one, Path(tmp) / f"episode{k}.npz", int(e))
    except (ProbeError, train.UsageError, DataError) as err:
        print(f"probe_episodes.py: error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    write_records(args.out / "episodes.jsonl.gz", rows)
    atomic_write_text(args.out / "episodes.md", markdown(rows))
    print(f"wrote {args.out / 'episodes.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
