"""Train a Stable-Baselines3 expert per Gymnasium task and save its demonstrations as ``.npz``.

Needs the extras, which the library and its tests do not: ``stable-baselines3``, ``rl_zoo3``
(only its hyperparameter files are read; ``pip install rl_zoo3 --no-deps`` is enough) and
``gymnasium[box2d]`` (LunarLander). It runs once, by hand, outside the tests; its outputs are
committed under ``docs/experts``.

For each task the expert is trained with RL Baselines3 Zoo's hyperparameters for that task and
algorithm (``rl_zoo3/hyperparams/{algo}.yml``; ``n_timesteps`` may be smaller than the zoo's when
the expert already reaches its target, see ``TASKS``), seeded by ``--seed``, on one torch thread.
As in the zoo's own training, the deterministic policy is scored during training (10 times, then
at the end, on the 20 reset seeds ``default_rng([seed, 3]).integers(0, 2**31, 20)``) and the best
weights are the expert; the scoring leaves the training itself unchanged. The deterministic expert
is then rolled out for ``--episodes`` episodes, reset with the seeds
``numpy.random.default_rng(seed).integers(0, 2**31, episodes)``, and the transitions are written to
``OUT/{task}.npz`` (``np.savez_compressed``, no pickles):

    states        float32 [N, obs_dim]  observation before the step (flattened)
    actions       int64   [N]
    next_states   float32 [N, obs_dim]  observation returned by step() (the terminal one at the end)
    trajectory_ids int64  [N]           episode index, 0 .. episodes-1
    steps         int64   [N]           step index within the episode, from 0
    terminated    bool    [N]           gymnasium's flags from step()
    truncated     bool    [N]

The uniform random policy is scored on 100 held-out reset seeds
(``default_rng([seed, 1]).integers(0, 2**31, 100)``). ``OUT/experts.json`` records, per task, the
algorithm, the hyperparameters as used, the training time, the expert's and the random policy's
undiscounted returns and the sizes, with the command, the hardware and the library versions;
``OUT/README.md`` is a table of the same numbers. ``--tasks`` regenerates some tasks alone and
merges them into an existing ``experts.json``. The SB3 model files go to ``--model-dir``
(``runs/experts``, outside version control).

    python scripts/train_experts.py
    python scripts/train_experts.py --tasks LunarLander-v3 --seed 0 --episodes 50 --out docs/experts

``--algo ppo`` (or ``dqn``) trains that algorithm instead for every task of ``--tasks``, with the
zoo's ``n_timesteps``, e.g. a PPO expert for CartPole-v1 beside the shipped DQN one:

    python scripts/train_experts.py --tasks CartPole-v1 --algo ppo --episodes 10 --out DIR
"""

from __future__ import annotations

import argparse
import ast
import copy
import hashlib
import importlib.metadata
import importlib.util
import io
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from lfd_torch.atomic import atomic_open, atomic_write_text


@dataclass(frozen=True)
class ExpertSpec:
    algo: str  # "dqn" or "ppo": the zoo file the hyperparameters come from
    n_timesteps: int | None = None  # None: the zoo's n_timesteps
    target: float = float("-inf")  # the expert's mean return is checked against it


# DQN where the zoo's DQN is fast on CPU and good; PPO for LunarLander, where the zoo's DQN
# (100k steps) ends unstable and PPO's 1M steps end well above 200.
TASKS: dict[str, ExpertSpec] = {
    "CartPole-v1": ExpertSpec("dqn", None, 475.0),
    "Acrobot-v1": ExpertSpec("dqn", None, -100.0),
    "MountainCar-v0": ExpertSpec("dqn", None, -120.0),
    "LunarLander-v3": ExpertSpec("ppo", None, 200.0),
}
RANDOM_EPISODES = 100
EVAL_EPISODES = 20  # checkpoint selection
EVALUATIONS = 10  # checkpoint evaluations per training, plus the final weights
VERSIONED = ("gymnasium", "stable-baselines3", "rl_zoo3", "torch", "numpy", "box2d")
# zoo keys that select wrappers rather than being arguments of the SB3 model
UNSUPPORTED = ("normalize", "normalize_kwargs", "frame_stack", "env_wrapper", "vec_env_wrapper",
               "callback")


def zoo_hyperparameters(task: str, algo: str) -> dict[str, Any]:
    """The zoo's entry for (task, algo), read from its yaml without importing rl_zoo3."""
    spec = importlib.util.find_spec("rl_zoo3")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("rl_zoo3 is not installed: pip install rl_zoo3 --no-deps")
    path = Path(list(spec.submodule_search_locations)[0]) / "hyperparams" / f"{algo}.yml"
    with path.open() as f:
        table = yaml.safe_load(f)
    if task not in table:
        raise SystemExit(f"{path} has no entry for {task}")
    return dict(table[task])


def _linear_schedule(initial: float) -> Callable[[float], float]:
    # the zoo's "lin_X": X times the remaining progress (1 at the start, 0 at the end)
    def schedule(progress_remaining: float) -> float:
        return progress_remaining * initial

    return schedule


def _dict_call(text: str) -> dict[str, Any]:
    """``"dict(net_arch=[256, 256])"`` -> ``{"net_arch": [256, 256]}`` (literals only, no eval)."""
    node = ast.parse(text, mode="eval").body
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
            and node.func.id == "dict" and not node.args):
        raise ValueError(f"unsupported policy_kwargs {text!r}")
    return {kw.arg: ast.literal_eval(kw.value) for kw in node.keywords if kw.arg is not None}


def model_arguments(hp: dict[str, Any]) -> tuple[str, int, dict[str, Any]]:
    """Split a zoo entry into (policy, n_envs, keyword arguments of the SB3 model)."""
    hp = dict(hp)
    bad = [k for k in UNSUPPORTED if hp.get(k)]
    if bad:
        raise NotImplementedError(f"zoo options {bad} are not supported here")
    for k in UNSUPPORTED:
        hp.pop(k, None)
    hp.pop("n_timesteps")
    policy = hp.pop("policy")
    n_envs = int(hp.pop("n_envs", 1))
    for key, value in list(hp.items()):
        if isinstance(value, str) and value.startswith("lin_"):
            hp[key] = _linear_schedule(float(value[len("lin_"):]))
    if isinstance(hp.get("policy_kwargs"), str):
        hp["policy_kwargs"] = _dict_call(hp["policy_kwargs"])
    return policy, n_envs, hp


class BestCheckpoint(BaseCallback):
    """Score the deterministic policy every ``every`` steps and at the end; keep the best weights.

    The zoo's own training keeps its best evaluated model the same way (``EvalCallback``). The
    scoring draws nothing from the training's random streams (greedy / mode actions, its own
    environment), so training runs exactly as without it.
    """

    def __init__(self, task: str, seeds: np.ndarray, every: int) -> None:
        super().__init__()
        self.task, self.seeds, self.every = task, seeds, every
        self.next_eval = every
        self.curve: list[list[float]] = []
        self.best_mean = -np.inf
        self.best_state: dict[str, torch.Tensor] | None = None
        self.best_timesteps = 0
        self.seconds = 0.0

    def _evaluate(self) -> None:
        start = time.perf_counter()
        _, returns = rollout(self.task, _greedy(self.model), self.seeds)
        mean = float(returns.mean())
        self.curve.append([int(self.num_timesteps), round(mean, 2), round(float(returns.std()), 2)])
        if mean >= self.best_mean:  # ties go to the longer-trained weights
            self.best_mean, self.best_timesteps = mean, int(self.num_timesteps)
            self.best_state = {k: v.detach().clone()
                               for k, v in self.model.policy.state_dict().items()}
        self.seconds += time.perf_counter() - start

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_eval:
            self.next_eval = (self.num_timesteps // self.every + 1) * self.every
            self._evaluate()
        return True

    def _on_training_end(self) -> None:
        if not self.curve or self.curve[-1][0] != self.num_timesteps:
            self._evaluate()


def _greedy(model: Any) -> Callable[[np.ndarray], int]:
    def act(obs: np.ndarray) -> int:
        action, _ = model.predict(obs, deterministic=True)
        return int(action)

    return act


def train_expert(
    task: str, spec: ExpertSpec, seed: int, eval_seeds: np.ndarray, model_dir: Path
) -> tuple[Any, dict]:
    hp = zoo_hyperparameters(task, spec.algo)
    zoo_n_timesteps = int(hp["n_timesteps"])
    n_timesteps = spec.n_timesteps if spec.n_timesteps is not None else zoo_n_timesteps
    used = copy.deepcopy(hp)
    used["n_timesteps"] = n_timesteps
    policy, n_envs, kwargs = model_arguments(hp)
    env = make_vec_env(task, n_envs=n_envs, seed=seed)
    algo_cls = {"dqn": DQN, "ppo": PPO}[spec.algo]
    model = algo_cls(policy, env, seed=seed, device="cpu", verbose=0, **kwargs)
    best = BestCheckpoint(task, eval_seeds, max(n_timesteps // EVALUATIONS, 1))
    start = time.perf_counter()
    model.learn(total_timesteps=n_timesteps, callback=best)
    seconds = time.perf_counter() - start
    env.close()
    trained = int(model.num_timesteps)  # whole rollouts: PPO may pass n_timesteps
    assert best.best_state is not None
    model.policy.load_state_dict(best.best_state)
    model_dir.mkdir(parents=True, exist_ok=True)
    model.save(model_dir / f"{task}-{spec.algo}-seed{seed}.zip")
    info = {
        "algo": spec.algo.upper(),
        "hyperparameters": used,
        "n_timesteps": n_timesteps,
        "zoo_n_timesteps": zoo_n_timesteps,
        "trained_timesteps": trained,
        "checkpoint_timesteps": best.best_timesteps,
        "train_seconds": round(seconds - best.seconds, 1),
        "checkpoint_eval_seconds": round(best.seconds, 1),
        "checkpoint_eval_episodes": len(eval_seeds),
        "checkpoint_eval_curve": best.curve,
    }
    return model, info


def rollout(
    task: str, act: Callable[[np.ndarray], int], seeds: np.ndarray
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Run one episode per reset seed; the transitions as arrays and each episode's return."""
    env = gym.make(task)
    cols: dict[str, list] = {k: [] for k in ("states", "actions", "next_states", "trajectory_ids",
                                             "steps", "terminated", "truncated")}
    returns = []
    for episode, reset_seed in enumerate(seeds):
        obs, _ = env.reset(seed=int(reset_seed))
        total, step, done = 0.0, 0, False
        while not done:
            action = act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            cols["states"].append(np.asarray(obs, dtype=np.float32).reshape(-1))
            cols["actions"].append(action)
            cols["next_states"].append(np.asarray(next_obs, dtype=np.float32).reshape(-1))
            cols["trajectory_ids"].append(episode)
            cols["steps"].append(step)
            cols["terminated"].append(bool(terminated))
            cols["truncated"].append(bool(truncated))
            total += float(reward)
            step += 1
            done = terminated or truncated
            obs = next_obs
        returns.append(total)
    env.close()
    arrays = {
        "states": np.stack(cols["states"]).astype(np.float32),
        "actions": np.asarray(cols["actions"], dtype=np.int64),
        "next_states": np.stack(cols["next_states"]).astype(np.float32),
        "trajectory_ids": np.asarray(cols["trajectory_ids"], dtype=np.int64),
        "steps": np.asarray(cols["steps"], dtype=np.int64),
        "terminated": np.asarray(cols["terminated"], dtype=bool),
        "truncated": np.asarray(cols["truncated"], dtype=bool),
    }
    return arrays, np.asarray(returns, dtype=np.float64)


def arrays_sha256(arrays: dict[str, np.ndarray]) -> str:
    """A digest of the arrays' names, dtypes, shapes and bytes (the zip's own bytes hold times)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> int:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    with atomic_open(path, "wb") as f:
        f.write(buffer.getvalue())
    return path.stat().st_size


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def hardware(threads: int) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{os.cpu_count()} CPU cores ({cpu}), torch {torch.__version__} CPU, "
            f"{threads} torch thread{'s' if threads != 1 else ''}")


def _pm(mean: float, std: float) -> str:
    return f"{mean:.1f} ± {std:.1f}"


def readme(record: dict, regenerate: str) -> str:
    lines = [
        "# Expert demonstrations",
        "",
        "One Stable-Baselines3 expert per Gymnasium task, trained with the RL Baselines3 Zoo",
        "hyperparameters for that task, and its deterministic rollouts. Returns are undiscounted:",
        "the expert's over the episodes saved here, the uniform random policy's over "
        f"{RANDOM_EPISODES} held-out",
        "reset seeds. `experts.json` holds the same numbers, the hyperparameters as used, the",
        "training times, the hardware and the library versions.",
        "",
        "| task | algorithm | timesteps | expert return | random return | episodes | transitions |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    order = [t for t in TASKS if t in record["tasks"]] + sorted(
        t for t in record["tasks"] if t not in TASKS)
    for task in order:
        r = record["tasks"][task]
        lines.append(
            f"| {task} | {r['algo']} | {r['n_timesteps']:,} "
            f"| {_pm(r['expert_return_mean'], r['expert_return_std'])} "
            f"| {_pm(r['random_return_mean'], r['random_return_std'])} "
            f"| {r['episodes']} | {r['transitions']:,} |"
        )
    lines += [
        "",
        "Each `{task}.npz` (`np.savez_compressed`, no pickles) holds, for N transitions:",
        "`states` float32 [N, obs_dim] (the observation before the step), `actions` int64 [N],",
        "`next_states` float32 [N, obs_dim] (the observation returned by `step()`, the terminal",
        "one at the end of an episode), `trajectory_ids` int64 [N] (episode index from 0), `steps`",
        "int64 [N] (step index within the episode from 0), and gymnasium's `terminated` and",
        "`truncated` flags, bool [N]. Episode i is reset with seed",
        "`numpy.random.default_rng(seed).integers(0, 2**31, episodes)[i]`.",
        "",
        "Regenerate everything (needs the extras `stable-baselines3`, `rl_zoo3`, "
        "`gymnasium[box2d]`):",
        "",
        "```",
        regenerate,
        "```",
        "",
        "`--tasks CartPole-v1` regenerates one task alone and merges it into `experts.json`.",
        f"Hardware of the recorded run: {record['hardware']}.",
        "",
    ]
    return "\n".join(lines)


def make_task(
    task: str, args: argparse.Namespace, seeds: dict[str, np.ndarray], command: str
) -> dict[str, Any]:
    """Train the task's expert, save its rollouts, score it and the random policy."""
    spec = TASKS[task] if args.algo is None else ExpertSpec(args.algo, None, TASKS[task].target)
    expert_seeds, random_seeds, eval_seeds = seeds["expert"], seeds["random"], seeds["eval"]
    print(f"{task}: training {spec.algo.upper()} ...", flush=True)
    model, info = train_expert(task, spec, args.seed, eval_seeds, args.model_dir)
    arrays, returns = rollout(task, _greedy(model), expert_seeds)
    env = gym.make(task)
    n_actions = int(env.action_space.n)
    env.close()
    rng = np.random.default_rng([args.seed, 2])
    _, random_returns = rollout(task, lambda _obs: int(rng.integers(n_actions)), random_seeds)
    size = save_npz(args.out / f"{task}.npz", arrays)
    info.update(
        expert_return_mean=float(returns.mean()),
        expert_return_std=float(returns.std()),
        random_return_mean=float(random_returns.mean()),
        random_return_std=float(random_returns.std()),
        episodes=len(expert_seeds),
        transitions=len(arrays["actions"]),
        seed=args.seed,
        npz_bytes=size,
        data_sha256=arrays_sha256(arrays),
        command=command,
    )
    verdict = "reaches" if info["expert_return_mean"] >= spec.target else "MISSES"
    print(f"{task}: {info['algo']} {info['n_timesteps']} steps in {info['train_seconds']} s; "
          f"expert {_pm(returns.mean(), returns.std())} ({verdict} target {spec.target}), "
          f"random {_pm(random_returns.mean(), random_returns.std())}; "
          f"{info['transitions']} transitions, {size / 1e6:.2f} MB", flush=True)
    return info


def regenerate(record: dict[str, Any], out: Path) -> str:
    """The commands that remake ``record``'s tasks as recorded (their seed, episodes and
    algorithm; one command per such group, ``--algo`` where it is not the task's own)."""
    groups: dict[tuple[int, int, str | None], list[str]] = {}
    for task in TASKS:
        if task in record["tasks"]:
            info = record["tasks"][task]
            algo = str(info["algo"]).lower()
            own = None if algo == TASKS[task].algo else algo
            key = (int(info["seed"]), int(info["episodes"]), own)
            groups.setdefault(key, []).append(task)
    lines = []
    for (seed, episodes, algo), tasks in groups.items():
        cmd = f"python scripts/train_experts.py --seed {seed} --episodes {episodes} --out {out}"
        if len(groups) > 1 or tasks != list(TASKS):
            cmd += " --tasks " + " ".join(tasks)
        lines.append(cmd + (f" --algo {algo}" if algo else ""))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=50, help="expert episodes saved per task")
    parser.add_argument("--out", type=Path, default=Path("docs/experts"))
    parser.add_argument("--model-dir", type=Path, default=Path("runs/experts"),
                        help="where the SB3 model zips go (kept out of version control)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--algo", choices=("dqn", "ppo"), default=None,
                        help="train this zoo algorithm for every task of --tasks, at the zoo's "
                        "n_timesteps (default: each task's own, see TASKS)")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    json_path = args.out / "experts.json"
    record: dict[str, Any] = {"tasks": {}}
    if json_path.exists():
        record = json.loads(json_path.read_text())
        record.setdefault("tasks", {})

    seeds = {
        "expert": np.random.default_rng(args.seed).integers(0, 2**31, args.episodes),
        "random": np.random.default_rng([args.seed, 1]).integers(0, 2**31, RANDOM_EPISODES),
        "eval": np.random.default_rng([args.seed, 3]).integers(0, 2**31, EVAL_EPISODES),
    }
    drawn = [int(x) for v in seeds.values() for x in v]
    if len(set(drawn)) != len(drawn):
        raise SystemExit("expert, random and checkpoint reset seeds overlap: try another --seed")

    for task in args.tasks:
        record["tasks"][task] = make_task(task, args, seeds, command)

    record["command"] = command
    record["hardware"] = hardware(args.threads)
    record["versions"] = versions()
    record = {k: record[k] for k in ("command", "hardware", "versions", "tasks")}
    atomic_write_text(json_path, json.dumps(record, indent=2) + "\n")
    atomic_write_text(args.out / "README.md", readme(record, regenerate(record, args.out)))
    total = sum(p.stat().st_size for p in args.out.glob("*.npz"))
    print(f"wrote {json_path} and {args.out / 'README.md'}; npz total {total / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
