"""Neural imitation on four Gymnasium control tasks: lfd_torch's Classif and RCAL against BC.

For each task (CartPole-v1, Acrobot-v1, MountainCar-v0, LunarLander-v3), each number N of expert
episodes (1, 3, 10; and on CartPole IQ-Learn's offline setting "1/20": one episode with every
20th transition kept), each seed k (0..4) and each method, one training run and one evaluation:

* ``classif``, ``rcal``: ``lfd_torch.train`` in-process (``--score mlp``; RCAL's D_NE is the
  uniform random policy's episodes, sampled from the env as ``--env`` runs do), with the flags of
  ``--lfd-flags`` appended;
* ``bc``: the peer, ``imitation``'s behavioural cloning (``imitation.algorithms.bc.BC`` with its
  own defaults: ``FeedForward32Policy`` (two hidden layers of 32), Adam lr 1e-3, ``ent_weight``
  1e-3, no L2, batch size 32, cut to the number of transitions when there are fewer), trained
  for ``--bc-batches`` minibatches, 3000 by default: the lfd runs take 300 Adam steps at lr
  1e-2, BC's learning rate is 10 times smaller, so 10 times the steps (300 left BC visibly
  undertrained on one CartPole episode: normalised score 0.4-0.6 where 3000 reach 1.0).
  ``torch.manual_seed(k)`` before it is built makes its initialisation and shuffling
  deterministic; its training time includes building the trainer (the data loader).

The N episodes of seed k are ``np.random.default_rng([k, N]).choice(episodes, N,
replace=False)`` ("1/20" takes the N=1 episode of the seed and keeps the rows ``arange(len) % 20
== 0``), and every method learns from exactly these transitions (each record holds their
SHA-256). Every policy is scored by ``lfd_torch.train.rollout_returns`` on the same held-out reset
seeds ``1_000_000 + k + j``, j < ``--eval-episodes``; the normalised score is ``(R - R_random) /
(R_expert - R_random)`` with the returns of ``experts.json``.

Needs the expert demonstrations ``{experts-dir}/{task}.npz`` (lfd_torch Transitions files) and
``{experts-dir}/experts.json`` (per task ``expert_return_mean`` and ``random_return_mean``), by
default in ``docs/experts``; gymnasium with box2d for LunarLander; and for the peer
``pip install imitation --no-deps`` (imitation 1.0.1 pins gymnasium 0.29 and stable-baselines3
2.2, but its BC runs under gymnasium 1.x and stable-baselines3 2.9; without it ``bc`` is skipped
with a note). Run from the repository root:

    python scripts/bench_gym.py                  # the whole protocol (resumable)
    python scripts/bench_gym.py --tasks CartPole-v1 --n-episodes 1 --seeds 0 1 --out /tmp/b
    python scripts/bench_gym.py --report-only    # rebuild gym.md and gym.png from the records

Torch runs on one thread by default (``--threads``): these networks are small, and on the
2-core machine two threads were several times slower, not faster (measured with other jobs
running). A tiny untimed run of each method comes first, so the first timed run does not pay for
the process's lazy initialisation.

It writes ``{out}/gym.jsonl.gz`` (one JSON line per task, N, seed and method; rewritten
atomically after every run, and rows already there are skipped, so a killed run continues where
it stopped), then ``{out}/gym.md`` (the table) and ``{out}/gym.png`` (the figure), ``out``
defaulting to ``docs/benchmarks``.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import hashlib
import io
import json
import os
import platform
import shlex
import sys
import tempfile
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lfd_torch import train
from lfd_torch.atomic import atomic_write_bytes, atomic_write_text
from lfd_torch.data import DataError, Transitions

TASKS = ("CartPole-v1", "Acrobot-v1", "MountainCar-v0", "LunarLander-v3")
METHODS = ("classif", "rcal", "bc")
LFD_METHODS = ("classif", "rcal")
RECORDS = "gym.jsonl.gz"
TABLE = "gym.md"
FIGURE = "gym.png"
DEFAULT_OUT = "docs/benchmarks"
BC_BATCH_SIZE = 32  # imitation's default
BC_BATCHES = 3000  # 10 x the lfd runs' 300 Adam steps: BC's lr is 1e-3, theirs 1e-2
EVAL_SEED_BASE = 1_000_000  # lfd_torch.train.eval_seed: 1,000,000 + seed


class BenchError(Exception):
    """A bad flag, a missing file or records of another protocol: one line, exit code 2."""


# ----------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class Setting:
    """N expert episodes, of which every ``every``-th transition is kept ("1/20": 1 and 20)."""

    n: int
    every: int = 1

    @classmethod
    def parse(cls, text: str) -> Setting:
        try:
            n, _, every = text.partition("/")
            setting = cls(int(n), int(every) if every else 1)
        except ValueError as err:
            raise BenchError(f"--n-episodes {text!r}: expected N or N/M, e.g. 3 or 1/20") from err
        if setting.n < 1 or setting.every < 1:
            raise BenchError(f"--n-episodes {text!r}: N and M must be >= 1")
        return setting

    @property
    def label(self) -> str:
        return str(self.n) if self.every == 1 else f"{self.n}/{self.every}"

    @property
    def x(self) -> float:
        """Where the setting sits on the figure's N axis (1/20 at 0.05)."""
        return self.n / self.every


@dataclass(frozen=True)
class Selection:
    """The transitions of one (task, setting, seed): what every method learns from."""

    data: Transitions
    episodes: list[int]  # trajectory ids of the file, in the order drawn
    sha256: str


def data_hash(states: Any, actions: Any, next_states: Any) -> str:
    """SHA-256 of the arrays a learner sees (tensors or arrays; dtype and shape included)."""
    digest = hashlib.sha256()
    for x in (states, actions, next_states):
        a = np.ascontiguousarray(x.detach().cpu().numpy() if torch.is_tensor(x) else x)
        digest.update(f"{a.dtype}{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def transitions_hash(data: Transitions) -> str:
    return data_hash(data.states, data.actions, data.next_states)


def select(data: Transitions, setting: Setting, seed: int) -> Selection:
    """The N episodes of ``seed`` (``default_rng([seed, N]).choice``, in file order), with every
    ``every``-th transition of each episode kept (``arange(len) % every == 0`` over its rows)."""
    traj = data.trajectory_ids.cpu().numpy()
    ids = np.unique(traj)
    if setting.n > len(ids):
        raise BenchError(f"N={setting.label} needs {setting.n} episodes, the file has {len(ids)}")
    chosen = ids[np.random.default_rng([seed, setting.n]).choice(len(ids), setting.n, False)]
    keep = torch.from_numpy(np.isin(traj, chosen))
    picked = data.select(keep).subsample(setting.every)  # what --demo-every keeps, too
    return Selection(picked, [int(e) for e in chosen], transitions_hash(picked))


# ----------------------------------------------------------------------------------- experts
def load_references(experts_dir: Path, tasks: Sequence[str]) -> dict[str, dict[str, float]]:
    """``{task: {"expert_return_mean", "random_return_mean"}}`` from ``experts.json`` (a mapping
    by task, optionally under ``"tasks"``, or a list of objects with ``"task"`` or ``"env"``)."""
    path = experts_dir / "experts.json"
    if not path.is_file():
        raise BenchError(f"no {path}: the expert returns are needed for the normalised score")
    raw = json.loads(path.read_text())
    if isinstance(raw, dict) and isinstance(raw.get("tasks"), dict | list):
        raw = raw["tasks"]
    if isinstance(raw, list):
        raw = {str(e.get("task", e.get("env"))): e for e in raw if isinstance(e, dict)}
    out = {}
    for task in tasks:
        entry = raw.get(task) if isinstance(raw, dict) else None
        if not isinstance(entry, dict) or not {"expert_return_mean", "random_return_mean"} <= set(
            entry
        ):
            raise BenchError(f"{path}: no expert_return_mean and random_return_mean for {task}")
        out[task] = {k: float(entry[k]) for k in ("expert_return_mean", "random_return_mean")}
    return out


def normalized(ret: float, ref: dict[str, float]) -> float:
    return (ret - ref["random_return_mean"]) / (
        ref["expert_return_mean"] - ref["random_return_mean"]
    )


# ----------------------------------------------------------------------------------- methods
def lfd_config(
    task: str, demos: str, method: str, seed: int, args: argparse.Namespace, every: int = 1
) -> Any:
    """The ``TrainConfig`` of one lfd run: ``--lfd-flags`` appended, but refused where they
    would change what the script fixes (the task, the transitions, the method, the seed and the
    evaluation episodes). ``every`` is ``--demo-every`` (the benchmark thins in :func:`select`)."""
    try:
        flags = shlex.split(args.lfd_flags)
    except ValueError as err:
        raise BenchError(f"--lfd-flags {args.lfd_flags!r}: {err}") from None
    argv = [
        "--env", task, "--demos", demos, "--algo", method, "--score", "mlp",
        "--seed", str(seed), "--no-progress", "--eval-episodes", str(args.eval_episodes),
        *(["--demo-every", str(every)] if every != 1 else []), *flags,
    ]  # fmt: skip
    cfg = train.parse_config(argv)
    chosen = (cfg.env, cfg.demos, cfg.algo, cfg.seed, cfg.demo_episodes, cfg.demo_every,
              cfg.eval_episodes)  # fmt: skip
    if chosen != (task, demos, method, seed, None, every, args.eval_episodes):
        raise BenchError(
            f"--lfd-flags {args.lfd_flags!r}: the script sets the task, the transitions, the "
            "method, the seed and the evaluation episodes itself; leave --env, --demos, "
            "--demo-episodes, --demo-every, --algo, --seed and --eval-episodes out of "
            "--lfd-flags (use the script's own options)"
        )
    train.check_config(cfg)
    return cfg


def mlp_settings(cfg: Any) -> tuple[str, bool]:
    """The activation and observation scaling an lfd run uses: its flags, else the task's
    (``train.task_defaults``)."""
    return train.mlp_activation(cfg), train.normalizes_obs(cfg)


def stored_mlp_settings(record: dict[str, Any]) -> tuple[str, bool]:
    """What a stored lfd record ran with (a record older than the flags ran ReLU on raw
    observations)."""
    config = record.get("lfd_config", {})
    return config.get("activation") or "relu", bool(config.get("normalize_obs") or False)


def stored_rcal_lr(record: dict[str, Any]) -> float | None:
    """The learning rate of RCAL's own steps in a stored lfd record: its ``lfd_config``'s
    ``rcal_lr``; a record without one (made before the rate had its own default) took its
    ``lr`` in both phases. None for Classif and for the subgradient (linear scores), which has
    no rate of its own for them (``train.rcal_lr``)."""
    if record.get("method") != "rcal":
        return None
    from lfd_torch.trainers.base import default_lr

    config = record.get("lfd_config", {})
    if config.get("optimizer") not in (None, "adam"):
        return None
    rate = config.get("rcal_lr")
    return float(rate if rate is not None else config.get("lr", default_lr("adam")))


def resolved_optim(cfg: Any) -> dict[str, Any]:
    """The optimiser settings an lfd run uses (``train.resolved_optim``: a dict in newer
    lfd_torch, an ``(optimizer, steps, lr)`` tuple before)."""
    optim = train.resolved_optim(cfg)
    if isinstance(optim, dict):
        return dict(optim)
    return dict(zip(("optimizer", "steps", "lr"), optim, strict=True))


def run_lfd(
    task: str, demos: str, method: str, seed: int, args: argparse.Namespace
) -> dict[str, Any]:
    cfg = lfd_config(task, demos, method, seed, args)
    problem = train.make_problem(cfg)
    _, metrics = train.fit_problem(cfg, problem)
    problem.env.close()
    config = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("demos", "out")}
    config.update(resolved_optim(cfg))
    config["rcal_lr"] = train.rcal_lr(cfg)  # RCAL's own steps (None for Classif)
    config["activation"], config["normalize_obs"] = mlp_settings(cfg)
    return {
        "lfd_config": config,  # every TrainConfig field, the defaults the run chose written out
        "returns": metrics["eval_returns"],
        "train_seconds": float(metrics["seconds"]),
        "eval_seed": train.eval_seed(cfg),
        "seen_sha256": transitions_hash(problem.expert),
        "n_transitions": len(problem.expert),
        "n_nonexpert": len(problem.transitions) - len(problem.expert),
        "train_accuracy": metrics.get("train_accuracy"),
        "eval_random_return_mean": metrics.get("random_return_mean"),
    }


def bc_available() -> bool:
    try:
        from imitation.algorithms import bc  # noqa: F401
        from imitation.data import types  # noqa: F401
    except Exception:  # ImportError, or a version clash raised while importing
        return False
    return True


def eval_settings(task: str, demos: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    """The first evaluation seed and the device of the lfd runs (``--lfd-flags`` included:
    ``--eval-seed`` and ``--device`` apply to BC too). Read from an RCAL config: it takes
    every flag Classif takes and RCAL's own (``--lam``, ``--rcal-lr``, ``--constraint``)."""
    cfg = lfd_config(task, demos, "rcal", seed, args)
    return {"eval_seed": train.eval_seed(cfg), "device": cfg.device}


def run_bc(
    task: str,
    demos: str,
    data: Transitions,
    seed: int,
    args: argparse.Namespace,
    n_batches: int | None = None,
) -> dict[str, Any]:
    """Train imitation's BC on ``data`` (``n_batches`` minibatches, default ``--bc-batches``)
    and score its deterministic policy on the lfd runs' evaluation seeds."""
    import gymnasium as gym
    from imitation.algorithms import bc
    from imitation.data import types
    from imitation.util import logger as imit_logger

    settings = eval_settings(task, demos, seed, args)
    env = gym.make(task)
    start = int(getattr(env.action_space, "start", 0))
    arrays = data.as_numpy()
    obs_dtype = env.observation_space.dtype
    obs = arrays["states"].astype(obs_dtype, copy=False)
    next_obs = arrays["next_states"].astype(obs_dtype, copy=False)
    acts = arrays["actions"] + start
    demonstrations = types.Transitions(
        obs=obs,
        acts=acts,
        infos=np.array([{}] * len(acts)),
        next_obs=next_obs,
        dones=arrays["terminated"] | arrays["truncated"],
    )
    batch_size = min(args.bc_batch_size, len(acts))
    n_batches = args.bc_batches if n_batches is None else n_batches
    with tempfile.TemporaryDirectory(prefix="bench_gym_bc.") as logdir:
        torch.manual_seed(seed)  # the policy's initialisation and the loader's shuffling
        t0 = time.perf_counter()
        trainer = bc.BC(
            observation_space=env.observation_space,
            action_space=env.action_space,
            demonstrations=demonstrations,
            rng=np.random.default_rng(seed),
            batch_size=batch_size,
            device=settings["device"],
            custom_logger=imit_logger.configure(logdir, format_strs=[]),
        )
        with warnings.catch_warnings():  # imitation logs float(loss) of a tensor with grad
            warnings.filterwarnings("ignore", message="Converting a tensor with requires_grad")
            trainer.train(n_batches=n_batches, progress_bar=False, log_interval=10**9)
        seconds = time.perf_counter() - t0
    policy = trainer.policy
    policy.set_training_mode(False)

    def act(o: Any) -> int:
        action, _ = policy.predict(o, deterministic=True)
        return int(action)

    returns = train.rollout_returns(env, act, args.eval_episodes, settings["eval_seed"])
    env.close()
    return {
        "returns": returns.tolist(),
        "train_seconds": seconds,
        "eval_seed": settings["eval_seed"],
        "seen_sha256": data_hash(obs, arrays["actions"], next_obs),
        "n_transitions": len(acts),
        "bc_batches": n_batches,
        "bc_batch_size": batch_size,
    }


# ----------------------------------------------------------------------------------- records
def record_key(row: dict[str, Any]) -> tuple[str, str, int, str]:
    return (row["task"], row["setting"], int(row["seed"]), row["method"])


def read_records(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    with gzip.open(path, "rt", encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def write_records(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """The whole records file, atomically (temporary file + ``os.replace``)."""
    text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows)
    atomic_write_bytes(path, gzip.compress(text.encode("utf-8"), mtime=0))


def protocol(method: str, args: argparse.Namespace, eval_seed: int) -> dict[str, Any]:
    """What a row depends on besides its key and data: a resumed row must match it."""
    out: dict[str, Any] = {"eval_episodes": args.eval_episodes, "eval_seed": eval_seed}
    if method in LFD_METHODS:
        out["lfd_flags"] = shlex.split(args.lfd_flags)
    else:
        out.update(bc_batches=args.bc_batches, bc_batch_size=args.bc_batch_size)
    return out


def hardware() -> str:
    from lfd_torch.experiments.runner import cpu_name

    device = "CUDA" if torch.cuda.is_available() else "CPU"
    return (
        f"{os.cpu_count()} CPU cores ({cpu_name()}), torch {torch.__version__} {device}, "
        f"{torch.get_num_threads()} torch thread(s)"
    )


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("lfd_torch", "torch", "numpy", "gymnasium", "stable_baselines3", "imitation"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


# ----------------------------------------------------------------------------------- the run
def say(line: str) -> None:
    print(line, flush=True)


def run_method(
    method: str, task: str, demos: str, sel: Selection, seed: int, args: argparse.Namespace
) -> dict[str, Any]:
    """One training run and its evaluation; checks that the learner saw the selection."""
    if method in LFD_METHODS:
        res = run_lfd(task, demos, method, seed, args)
    else:
        res = run_bc(task, demos, sel.data, seed, args)
    if res["seen_sha256"] != sel.sha256:
        raise RuntimeError(
            f"{method} saw other transitions than the selection ({res['seen_sha256']} != "
            f"{sel.sha256})"
        )
    return res


def warm_up(
    methods: Sequence[str], task: str, demos: str, sel: Selection, args: argparse.Namespace
) -> None:
    """One tiny untimed run of each method, so that the first timed run does not pay for the
    process's lazy initialisations (imports, allocator, first kernels)."""
    quick = argparse.Namespace(**{**vars(args), "eval_episodes": 1})
    quick.lfd_flags = f"{args.lfd_flags} --steps 2 --nonexpert-trajectories 2"
    for method in methods:
        if method in LFD_METHODS:
            run_lfd(task, demos, method, 0, quick)
        else:
            run_bc(task, demos, sel.data, 0, quick, n_batches=2)


def run_all(args: argparse.Namespace, command: str) -> list[dict[str, Any]]:
    """Every (task, setting, seed, method) of the flags not yet in the records; returns them."""
    out = Path(args.out)
    records_path = out / RECORDS
    experts_dir = Path(args.experts_dir)
    settings = [Setting.parse(s) for s in args.n_episodes]
    methods = list(dict.fromkeys(args.methods))
    if "bc" in methods and not bc_available():
        say("note: imitation is not importable, skipping bc (pip install imitation --no-deps)")
        methods.remove("bc")
    refs = load_references(experts_dir, args.tasks)
    rows = read_records(records_path)
    done = {record_key(r): r for r in rows}
    hw, libs = hardware(), versions()
    warm = False
    for task in args.tasks:
        try:
            data = Transitions.load(experts_dir / f"{task}.npz")
        except DataError as err:
            raise BenchError(str(err)) from err
        n_available = data.n_trajectories
        subsampled = "all" in args.subsample_tasks or task in args.subsample_tasks
        for setting in settings:
            if setting.every > 1 and not subsampled:
                continue
            if setting.n > n_available:
                say(f"note: {task} has {n_available} episodes, skipping N={setting.label}")
                continue
            for seed in args.seeds:
                sel = select(data, setting, seed)
                first_eval = eval_settings(task, "demos.npz", seed, args)["eval_seed"]
                todo = []
                for method in methods:
                    key = (task, setting.label, seed, method)
                    old, now = done.get(key), protocol(method, args, first_eval)
                    if old is None:
                        todo.append(method)
                        continue
                    if method != "bc":
                        cfg = lfd_config(task, "demos.npz", method, seed, args)
                        if stored_mlp_settings(old) != mlp_settings(cfg):
                            raise BenchError(
                                f"{records_path} holds {key} run with activation, normalize_obs "
                                f"= {stored_mlp_settings(old)}; these flags and the task's "
                                f"defaults give {mlp_settings(cfg)}: write to another --out"
                            )
                        if stored_rcal_lr(old) != train.rcal_lr(cfg):
                            raise BenchError(
                                f"{records_path} holds {key} run with RCAL's own steps at "
                                f"{stored_rcal_lr(old)}; these flags give {train.rcal_lr(cfg)} "
                                "(--rcal-lr): write to another --out"
                            )
                    if old["data_sha256"] != sel.sha256 or old["protocol"] != now:
                        raise BenchError(
                            f"{records_path} holds {key} from other data or flags "
                            f"({old['protocol']}, data {old['data_sha256'][:12]}; now {now}, data "
                            f"{sel.sha256[:12]}): write to another --out"
                        )
                    else:
                        say(f"{task} N={setting.label} seed={seed} {method}: done, skipped")
                if not todo:
                    continue
                with tempfile.TemporaryDirectory(prefix="bench_gym.") as tmp:
                    demos = os.path.join(tmp, f"{task}__{setting.n}_{setting.every}__{seed}.npz")
                    sel.data.save(demos)
                    if not warm:
                        warm_up(todo, task, demos, sel, args)
                        warm = True
                    for method in todo:
                        res = run_method(method, task, demos, sel, seed, args)
                        returns = np.asarray(res.pop("returns"), dtype=np.float64)
                        row = {
                            "task": task,
                            "setting": setting.label,
                            "n_episodes": setting.n,
                            "every": setting.every,
                            "seed": seed,
                            "method": method,
                            "episodes": sel.episodes,
                            "data_sha256": sel.sha256,
                            "return_mean": float(returns.mean()),
                            "return_std": float(returns.std()),
                            "eval_returns": returns.tolist(),
                            "normalized_score": normalized(float(returns.mean()), refs[task]),
                            **refs[task],
                            **res,
                            "protocol": protocol(method, args, first_eval),
                            "command": command,
                            "hardware": hw,
                            "versions": libs,
                        }
                        rows.append(row)
                        done[record_key(row)] = row
                        write_records(records_path, rows)
                        say(
                            f"{task} N={setting.label} seed={seed} {method}: return "
                            f"{row['return_mean']:.1f} ± {row['return_std']:.1f}, score "
                            f"{row['normalized_score']:.3f}, {row['train_seconds']:.2f}s train, "
                            f"{row['n_transitions']} transitions"
                        )
    return rows


# ----------------------------------------------------------------------------------- report
def _order(rows: Sequence[dict[str, Any]], field: str, known: Sequence[str]) -> list[str]:
    present = list(dict.fromkeys(r[field] for r in rows))
    return [k for k in known if k in present] + [k for k in present if k not in known]


def summarize(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str, str], dict[str, float]]:
    """``{(task, setting, method): mean and std over seeds of the normalised score, mean train
    seconds, mean transitions, seeds}``."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["setting"], r["method"]), []).append(r)
    out = {}
    for key, group in groups.items():
        scores = np.array([g["normalized_score"] for g in group], dtype=np.float64)
        out[key] = {
            "score_mean": float(scores.mean()),
            "score_std": float(scores.std()),
            "seconds": float(np.mean([g["train_seconds"] for g in group])),
            "transitions": float(np.mean([g["n_transitions"] for g in group])),
            "return_mean": float(np.mean([g["return_mean"] for g in group])),
            "seeds": len(group),
        }
    return out


def paired(
    rows: Sequence[dict[str, Any]], method: str, baseline: str
) -> dict[tuple[str, str], dict[str, float]]:
    """``{(task, setting): the paired difference method - baseline of the normalised score}``:
    over the seeds where both ran on the same transitions (``data_sha256``), the mean, the
    half-width of its 95% Student-t interval (nan below two seeds), the seeds, and the seeds
    where ``method`` scored at least ``baseline``."""
    from scipy import stats as scipy_stats  # type: ignore[import-untyped]

    by_key: dict[tuple[str, str, int, str], dict[str, Any]] = {}
    for r in rows:
        key = record_key(r)
        if key in by_key:
            raise BenchError(f"{key[0]} N={key[1]} seed={key[2]} {key[3]}: two records")
        if not np.isfinite(float(r["normalized_score"])):
            raise BenchError(
                f"{key[0]} N={key[1]} seed={key[2]} {key[3]}: normalised score "
                f"{r['normalized_score']}; rescore it (--rescore) or rerun it"
            )
        by_key[key] = r
    diffs: dict[tuple[str, str], list[float]] = {}
    for (task, setting, seed, m), r in by_key.items():
        other = by_key.get((task, setting, seed, baseline))
        if m != method or other is None:
            continue
        if other["data_sha256"] != r["data_sha256"]:
            raise BenchError(
                f"{task} N={setting} seed={seed}: {method} and {baseline} learned from different "
                "transitions (data_sha256 differs); pair records of one benchmark's selections"
            )
        diffs.setdefault((task, setting), []).append(
            float(r["normalized_score"]) - float(other["normalized_score"])
        )
    out = {}
    for cell, d in diffs.items():
        x = np.asarray(d, dtype=np.float64)
        n = len(x)
        half = (
            float(scipy_stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / np.sqrt(n))
            if n > 1
            else float("nan")
        )
        out[cell] = {
            "mean": float(x.mean()),
            "half_width": half,
            "seeds": n,
            "at_least": int((x >= 0).sum()),
        }
    return out


def _settings_of(rows: Sequence[dict[str, Any]], task: str) -> list[Setting]:
    found = {Setting(int(r["n_episodes"]), int(r["every"])) for r in rows if r["task"] == task}
    return sorted(found, key=lambda s: (s.x, s.every))


def markdown(rows: Sequence[dict[str, Any]], pooled_by: str | None = None) -> str:
    stats = summarize(rows)
    tasks = _order(rows, "task", TASKS)
    methods = _order(rows, "method", METHODS)
    lines = [
        "# Neural imitation on Gymnasium control tasks",
        "",
        "Normalised score `(R - R_random) / (R_expert - R_random)` (1: the expert, 0: the uniform "
        "random policy; returns of `experts.json`), mean ± std over seeds, of each method's "
        "greedy policy over held-out evaluation episodes (reset seeds 1,000,000 + seed + j), "
        "and its mean training seconds. N: expert episodes; `1/20`: one episode, every 20th "
        "transition kept. Every method of a row learns from the same transitions. Written by "
        "`scripts/bench_gym.py`; the figure is `gym.png`.",
        "",
    ]
    header = ["task", "N", "seeds", "transitions"]
    for m in methods:
        header += [f"{m} score", f"{m} s"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for task in tasks:
        for setting in _settings_of(rows, task):
            cells = [s for m in methods if (s := stats.get((task, setting.label, m)))]
            seeds = sorted({c["seeds"] for c in cells})
            transitions = cells[0]["transitions"] if cells else float("nan")
            row = [task, setting.label, "/".join(map(str, seeds)), f"{transitions:.0f}"]
            for m in methods:
                s = stats.get((task, setting.label, m))
                row += (
                    [f"{s['score_mean']:.3f} ± {s['score_std']:.3f}", f"{s['seconds']:.2f}"]
                    if s
                    else ["", ""]
                )
            lines.append("| " + " | ".join(row) + " |")
    if "bc" in methods and len(methods) > 1:
        others = [m for m in methods if m != "bc"]
        lines += [
            "",
            "Paired differences against BC (same seed, same transitions): mean of "
            "`score(method) - score(bc)` over the seeds, ± the half-width of its 95% Student-t "
            "interval, and in brackets the seeds where the method scored at least BC's.",
            "",
            "| task | N | " + " | ".join(f"{m} - bc" for m in others) + " |",
            "|---|---|" + "---|" * len(others),
        ]
        diffs = {m: paired(rows, m, "bc") for m in others}
        for task in tasks:
            for setting in _settings_of(rows, task):
                row = [task, setting.label]
                for m in others:
                    d = diffs[m].get((task, setting.label))
                    row.append(
                        f"{d['mean']:+.3f} ± {d['half_width']:.3f} "
                        f"({d['at_least']}/{d['seeds']:.0f})"
                        if d
                        else ""
                    )
                lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Reference returns (`experts.json`):", ""]
    lines += ["| task | expert | random |", "|---|---|---|"]
    for task in tasks:
        r = next(r for r in rows if r["task"] == task)
        lines.append(f"| {task} | {r['expert_return_mean']:.2f} | {r['random_return_mean']:.2f} |")
    protocols = {m: next(r["protocol"] for r in rows if r["method"] == m) for m in methods}
    lines += ["", "Settings:", ""]
    for m in methods:
        extra = ""
        if m == "bc":
            r = next(r for r in rows if r["method"] == "bc")
            extra = (
                f"; imitation BC defaults (FeedForward32Policy, Adam lr 1e-3), "
                f"{r['bc_batches']} minibatches of min({r['protocol']['bc_batch_size']}, "
                "transitions)"
            )
        if m != "bc":
            used = dict.fromkeys(
                (r["task"], *stored_mlp_settings(r)) for r in rows if r["method"] == m
            )
            extra = "; " + ", ".join(
                f"{task} {act}{' on standardised observations' if norm else ''}"
                for task, act, norm in used
            )
        lines.append(f"- `{m}`: `{json.dumps(protocols[m], sort_keys=True)}`{extra}")
    lines += ["", "Produced by:", ""]
    for command in dict.fromkeys(r["command"] for r in rows):
        lines.append(f"    {command}")
    if pooled_by:
        lines += ["", "Pooled into this table by:", "", f"    {pooled_by}"]
    lines += ["", "Hardware: " + "; ".join(dict.fromkeys(r["hardware"] for r in rows)) + "."]
    libs = dict.fromkeys(", ".join(f"{k} {v}" for k, v in r["versions"].items()) for r in rows)
    lines += ["", "Versions: " + "; ".join(libs) + ".", ""]
    return "\n".join(lines)


def figure(rows: Sequence[dict[str, Any]]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = summarize(rows)
    tasks = _order(rows, "task", TASKS)
    methods = _order(rows, "method", METHODS)
    colors = {m: f"C{i}" for i, m in enumerate(methods)}
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        settings = _settings_of(rows, task)
        for i, m in enumerate(methods):
            shift = 1.08 ** (i - (len(methods) - 1) / 2)  # methods side by side, not on top
            full = [s for s in settings if s.every == 1 and (task, s.label, m) in stats]
            sub = [s for s in settings if s.every > 1 and (task, s.label, m) in stats]
            for group, style in ((full, "-o"), (sub, "s")):
                if not group:
                    continue
                ax.errorbar(
                    [s.x * shift for s in group],
                    [stats[(task, s.label, m)]["score_mean"] for s in group],
                    yerr=[stats[(task, s.label, m)]["score_std"] for s in group],
                    fmt=style,
                    color=colors[m],
                    capsize=3,
                    label=m if group is full or not full else None,
                )
        ax.axhline(1.0, color="0.6", ls="--", lw=0.8)
        ax.axhline(0.0, color="0.6", ls=":", lw=0.8)
        ax.set_xscale("log")
        ax.set_xticks([s.x for s in settings], [s.label for s in settings])
        ax.minorticks_off()
        if settings:
            ax.set_xlim(min(s.x for s in settings) / 1.6, max(s.x for s in settings) * 1.6)
        ax.set_title(task)
        ax.set_xlabel("expert episodes N")
    axes[0][0].set_ylabel("normalised score")
    axes[0][0].legend(loc="best", fontsize="small")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return buf.getvalue()


def rescore(out: Path, experts_dir: Path) -> None:
    """Recompute every record's normalised score from the returns of ``experts.json`` (e.g. once
    the experts' reference returns are measured anew); the returns themselves are untouched."""
    rows = read_records(out / RECORDS)
    refs = load_references(experts_dir, sorted({r["task"] for r in rows}))
    for r in rows:
        r.update(refs[r["task"]])
        r["normalized_score"] = normalized(float(r["return_mean"]), refs[r["task"]])
    write_records(out / RECORDS, rows)
    say(f"{len(rows)} records rescored with {experts_dir / 'experts.json'}")


def pooled_records(out: Path, pool: Sequence[Path] = ()) -> list[dict[str, Any]]:
    """The records of ``out`` and of every ``pool`` folder, in that order. A (task, setting,
    seed, method) found twice must be the same record; the report of several runs (e.g. seeds
    0-4 and held-out seeds 5-9) is then one table."""
    rows: dict[tuple[str, str, int, str], dict[str, Any]] = {}
    settings: dict[tuple[str, str], tuple[str, Path]] = {}  # (task, method) -> what it ran under
    for folder in (out, *pool):
        path = folder / RECORDS
        if folder != out and not path.is_file():
            raise BenchError(f"--pool {folder}: no {RECORDS} there")
        for r in read_records(path):
            key = record_key(r)
            if key in rows and rows[key] != r:
                raise BenchError(
                    f"--pool {folder}: {key[0]} N={key[1]} seed={key[2]} {key[3]} is already a "
                    "different record; pool runs of different seeds or methods"
                )
            rows[key] = r
            ran_under = json.dumps(
                {
                    "protocol": {k: v for k, v in r["protocol"].items() if k != "eval_seed"},
                    "expert_return_mean": r["expert_return_mean"],
                    "random_return_mean": r["random_return_mean"],
                },
                sort_keys=True,
            )
            first = settings.setdefault((r["task"], r["method"]), (ran_under, folder))
            if first[0] != ran_under:
                raise BenchError(
                    f"--pool {folder}: its {r['task']} {r['method']} records ran under other "
                    f"settings or reference returns than those of {first[1]} ({ran_under} "
                    f"against {first[0]}); pool runs of one protocol"
                )
    return list(rows.values())


def report(out: Path, pool: Sequence[Path] = (), command: str | None = None) -> None:
    rows = pooled_records(out, pool)
    if not rows:
        raise BenchError(f"no records in {out / RECORDS}; run the benchmark first")
    atomic_write_text(out / TABLE, markdown(rows, pooled_by=command if pool else None))
    atomic_write_bytes(out / FIGURE, figure(rows))
    say(f"{len(rows)} records -> {out / TABLE}, {out / FIGURE}")


# ----------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python scripts/bench_gym.py",
        description=(__doc__ or "").splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), help="Gymnasium ids")
    parser.add_argument(
        "--n-episodes",
        nargs="+",
        default=["1", "3", "10", "1/20"],
        help="expert episodes per run; N/M keeps every M-th transition of N episodes",
    )
    parser.add_argument(
        "--subsample-tasks",
        nargs="+",
        default=["CartPole-v1"],
        help="the tasks on which the N/M settings run ('all': every task)",
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--experts-dir", default="docs/experts", help="{task}.npz, experts.json")
    parser.add_argument(
        "--out", help="directory of gym.jsonl.gz, gym.md and gym.png (default: docs/benchmarks)"
    )
    parser.add_argument(
        "--lfd-flags",
        default="",
        help="extra lfd_torch.train flags for classif and rcal, quoted, e.g. '--steps 1000 "
        "--lr 3e-3' (a single flag: --lfd-flags=--normalize-obs)",
    )
    parser.add_argument("--eval-episodes", type=int, default=20, help="rollouts per policy")
    parser.add_argument(
        "--bc-batches",
        type=int,
        default=BC_BATCHES,
        help="BC minibatches (Adam steps, lr 1e-3): 10 x the lfd runs' 300 steps at lr 1e-2",
    )
    parser.add_argument(
        "--bc-batch-size",
        type=int,
        default=BC_BATCH_SIZE,
        help="BC minibatch size (imitation's default), cut to the number of transitions",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument(
        "--report-only", action="store_true", help="rebuild gym.md and gym.png from the records"
    )
    parser.add_argument(
        "--pool",
        nargs="+",
        type=Path,
        default=[],
        metavar="DIR",
        help="with --report-only: also read the records of these benchmark folders (e.g. other "
        "seeds) into --out's gym.md and gym.png; --out's own records, if any, are not rewritten",
    )
    parser.add_argument(
        "--rescore",
        action="store_true",
        help="recompute the records' normalised scores from --experts-dir's experts.json first",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    command = shlex.join(["python", "scripts/bench_gym.py", *argv])
    try:
        if args.eval_episodes < 1 or args.bc_batch_size < 1:
            raise BenchError("--eval-episodes and --bc-batch-size must be >= 1")
        if args.bc_batches < 1:
            raise BenchError("--bc-batches must be >= 1")
        if args.pool and not args.report_only:
            raise BenchError("--pool reads records into a report: add --report-only")
        if args.pool and args.out is None:
            raise BenchError(
                "--pool writes its table to --out: name the folder (the default, "
                "docs/benchmarks, holds the benchmark's own table)"
            )
        args.out = args.out or DEFAULT_OUT
        if args.pool and args.rescore:
            raise BenchError("--pool and --rescore together: rescore each folder on its own first")
        if not args.report_only:
            run_all(args, command)
        if args.rescore:
            rescore(Path(args.out), Path(args.experts_dir))
        report(Path(args.out), args.pool, command)
    except (BenchError, train.UsageError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
