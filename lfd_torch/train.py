"""``python -m lfd_torch.train``: train one learner and write a run directory.

The application layer: the only place (with :mod:`lfd_torch.experiments`) that wires ``envs`` to
``trainers``. With no flags it trains RCAL (tabular basis, known dynamics: the paper's setting 1) on
a d=2 Garnet from 5 expert trajectories and 200 random ones, and prints ``T``.

A run directory holds ``config.json`` (the resolved config), ``metrics.json``, ``policy.npy``
``[S, A]``, ``mdp.npz`` (Garnet runs), ``score.pt`` (learners with a score function, not Proj,
MWAL or MMP: a state dict; load it with ``torch.load(..., weights_only=True)``), ``reward.npy``
(IRL algorithms) and the TensorBoard events. It is written in a temporary directory and renamed
into place when complete.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast, get_args

# the command line: no torch there, so that `--help` and a bad flag are answered before the
# heavy imports below (this module's imports after this block are E402 by design)
from lfd_torch.config import ALGOS as ALGOS  # re-exported: the CLI's names live here too
from lfd_torch.config import (
    GARNET_ENV,
    TRAJECTORY_MATCHING,
    Activation,
    CSIHead,
    TrainConfig,
    UsageError,
    parse_config,
)
from lfd_torch.config import build_parser as build_parser

if __name__ == "__main__":
    parse_config()  # exits on --help and on a bad flag; main() parses again below

import numpy as np
import torch

from lfd_torch.data import DataError, Transitions, sample_mdp, uniform_policy
from lfd_torch.evaluation import expert_value, normalized_error, normalized_error_of_reward
from lfd_torch.features import (
    CoordinateFeatures,
    ObservationFeatures,
    RBFFeatures,
    StateFeatures,
    TabularFeatures,
)
from lfd_torch.logging import RunLogger
from lfd_torch.mdp import EvalMethod, TabularMDP, fast_method
from lfd_torch.runs import GreedyPolicy
from lfd_torch.scores import LinearScore, MLPScore, ScoreFunction

CONSTRAINT_WEIGHTS = {"l1": 0.1, "state-only": 10.0, "state-only-pairs": 10.0, "l2": 1.0}
"""The weight of a ``--constraint NAME`` given without one (a user's class: 1)."""


def parse_constraints(
    cfg: TrainConfig, problem: Problem | None = None, *, build: bool = True
) -> list[tuple[Any, float]]:
    """``--constraint`` as ``(RewardConstraint, weight)`` pairs for RCAL's ``extra_constraints``
    (``l1`` is RCAL's own term: it sets ``lam`` instead, see :func:`rcal_lam`). A user's
    ``module:Class`` is built by ``Class.from_problem(problem)`` when it has that classmethod
    (a constraint that needs the grid's coordinates, say), else by ``Class()``. ``build=False``
    checks names, weights and classes without building (a sweep's arguments, before any
    problem exists): the pairs then hold the classes."""
    import importlib
    import math

    from lfd_torch.trainers import (
        L2Reward,
        RewardConstraint,
        StateOnlyPairReward,
        StateOnlyReward,
    )

    builtin: dict[str, Callable[[], RewardConstraint]] = {
        "state-only": StateOnlyReward,
        "state-only-pairs": StateOnlyPairReward,
        "l2": L2Reward,
    }

    out: list[tuple[Any, float]] = []
    for text in cfg.constraint:
        name, weight = _split_constraint(text)
        if not (math.isfinite(weight) and weight >= 0):
            raise UsageError(f"--constraint {text}: the weight must be finite and >= 0")
        if name == "l1":
            continue
        if name in builtin:
            out.append((builtin[name](), weight))
            continue
        module_name, colon, class_name = name.partition(":")
        if not colon or not module_name or not class_name:
            known = ", ".join(CONSTRAINT_WEIGHTS)
            raise UsageError(
                f"--constraint {text}: unknown name {name!r}; use one of {known}, or "
                "module:Class for your own RewardConstraint"
            )
        try:
            cls = getattr(importlib.import_module(module_name), class_name)
        except Exception as err:  # a user's module: a missing name, or one that fails to run
            raise UsageError(f"--constraint {text}: cannot import {name} ({err})") from None
        if not (isinstance(cls, type) and issubclass(cls, RewardConstraint)):
            raise UsageError(f"--constraint {text}: {name} is not a RewardConstraint subclass")
        if not build:
            out.append((cls, weight))
            continue
        try:
            made = cls.from_problem(problem) if hasattr(cls, "from_problem") else cls()
        except Exception as err:  # a user's constructor: report it in one line
            raise UsageError(f"--constraint {text}: building {name} failed ({err})") from None
        out.append((made, weight))
    return out


def _split_constraint(text: str) -> tuple[str, float]:
    """``NAME[:WEIGHT]`` as ``(name, weight)``; ``module:Class`` alone has no weight."""
    head, sep, tail = text.rpartition(":")
    if sep:
        try:
            return head, float(tail)
        except ValueError:
            if head in CONSTRAINT_WEIGHTS:
                raise UsageError(
                    f"--constraint {text}: the weight {tail!r} is not a number"
                ) from None
    return text, CONSTRAINT_WEIGHTS.get(text, 1.0)


LAM_DEFAULT = 0.1
"""RCAL's lambda for linear and boosted scores: the paper's (SPEC section 7)."""

MLP_LAM_DEFAULT = 0.01
"""RCAL's lambda for ``--score mlp``. Chosen on the control-task benchmark (docs/control.md):
with 0.1 the penalty over D_NE flattens the Q-network where there is no expert data, and
RCAL-MLP (ReLU, raw observations) scored 0.004 from one LunarLander episode (0.54 with 0.01);
over the benchmark's 13 settings the mean normalised score went from 0.76 to 0.86 (measured with
RCAL's own steps at the warm start's rate, ``--rcal-lr 0.01``)."""


def default_lam(cfg: TrainConfig) -> float:
    """``--lam``, else the default of the run's score function."""
    if cfg.lam is not None:
        return cfg.lam
    return MLP_LAM_DEFAULT if cfg.score == "mlp" else LAM_DEFAULT


def rcal_lam(cfg: TrainConfig) -> float:
    """RCAL's lambda: ``--constraint l1:W`` when given (the last one), else ``--lam`` (its
    default: :func:`default_lam`)."""
    lam = default_lam(cfg)
    for text in cfg.constraint:
        name, weight = _split_constraint(text)
        if name == "l1":
            lam = weight
    return lam


# ------------------------------------------------------------------------------------ problem
@dataclass
class Problem:
    """What a run learns from and is judged on."""

    expert: Transitions
    transitions: Transitions
    n_actions: int
    gamma: float
    n_states: int | None
    mdp: TabularMDP | None  # the true model, when the env has one (evaluation only)
    coords: np.ndarray | None
    env: Any = None
    obs_dim: int | None = None
    save_mdp: Callable[[Path], Any] | None = None
    garnet: Any = None  # the source Garnet (Garnet runs)
    transfer: Any = None  # the target Garnet of --transfer-seed / --transfer-gamma
    transfer_env: Any = None  # the env with the dynamics of --transfer-env-kwargs


def _garnet_problem(cfg: TrainConfig) -> Problem:
    from lfd_torch.envs import make_garnet

    if cfg.env_kwargs.strip():
        raise UsageError(
            "--env-kwargs applies to --env IDs made by gym.make; the Garnet takes --n-dims, "
            "--garnet-seed and --gamma"
        )
    garnet = make_garnet(cfg.n_dims, gamma=cfg.gamma, seed=cfg.garnet_seed)
    rng = np.random.default_rng(cfg.seed)
    if cfg.demos is not None:
        expert = first_episodes(load_demos(cfg.demos, garnet.n_states, garnet.n_actions), cfg)
    else:
        expert = sample_mdp(
            garnet.mdp,
            garnet.expert_policy,
            n_trajectories=cfg.expert_trajectories,
            horizon=cfg.expert_horizon,
            rng=rng,
        )
    if cfg.nonexpert_demos is not None:  # D_NE from a file, as on an --env
        nonexpert = load_demos(
            cfg.nonexpert_demos, garnet.n_states, garnet.n_actions, flag="--nonexpert-demos"
        )
    else:
        nonexpert = sample_mdp(
            garnet.mdp,
            uniform_policy(garnet.n_states, garnet.n_actions),
            n_trajectories=cfg.nonexpert_trajectories,
            horizon=cfg.nonexpert_horizon,
            rng=rng,
        )
    return garnet_problem(garnet, expert, nonexpert, cfg.gamma)


def garnet_problem(
    garnet: Any, expert: Transitions, nonexpert: Transitions, gamma: float
) -> Problem:
    """A Garnet with D_E and D_NE: D_R = D_E ∪ D_NE, the model kept for evaluation."""
    return Problem(
        expert=expert,
        transitions=expert + nonexpert if len(nonexpert) else expert,
        n_actions=garnet.n_actions,
        gamma=gamma,
        n_states=garnet.n_states,
        mdp=garnet.mdp,
        coords=garnet.coords,
        save_mdp=garnet.save,
        garnet=garnet,
    )


def load_demos(
    path: str,
    n_states: int | None,
    n_actions: int,
    obs_dim: int | None = None,
    flag: str = "--demos",
) -> Transitions:
    """Demonstrations from a Transitions ``.npz`` file or a local Minari dataset (id or
    directory), checked against the env's spaces; every problem is one :class:`UsageError`."""
    try:
        if os.path.isfile(path) or path.endswith(".npz"):
            if not os.path.isfile(path):
                raise UsageError(f"{flag} {path}: no such file")
            data = Transitions.load(path)
        else:
            from lfd_torch.minari_io import load_minari

            data = load_minari(path)
        data.validate(n_states=n_states, n_actions=n_actions)
    except (DataError, ImportError) as err:
        raise UsageError(f"{flag} {path}: {err}") from err
    if obs_dim is not None:
        if data.is_tabular:
            raise UsageError(
                f"{flag} {path}: integer states, but the env observes vectors of {obs_dim} "
                "floats; record the observations, not state indices"
            )
        if data.states.shape[1] != obs_dim:
            raise UsageError(
                f"{flag} {path}: observations have {data.states.shape[1]} values, the env's have "
                f"{obs_dim}; were these demonstrations recorded on another env?"
            )
    return data


def first_episodes(data: Transitions, cfg: TrainConfig) -> Transitions:
    """The first ``--demo-episodes`` trajectories of ``data`` (by trajectory id), or all, with
    every ``--demo-every``-th step of each kept (:meth:`Transitions.subsample`)."""
    if cfg.demo_episodes is not None:
        ids = torch.unique(data.trajectory_ids)
        if cfg.demo_episodes > len(ids):
            raise UsageError(
                f"--demo-episodes {cfg.demo_episodes}: --demos holds only {len(ids)} trajectories"
            )
        data = data.select(torch.isin(data.trajectory_ids, ids[: cfg.demo_episodes]))
    return data.subsample(cfg.demo_every)


def make_env(cfg: TrainConfig) -> Any:
    """``gym.make(--env, **--env-kwargs)``, every failure one :class:`UsageError`."""
    import gymnasium as gym

    import lfd_torch.envs  # noqa: F401  (registers lfd/ ids)

    kwargs = _json_object(cfg.env_kwargs, "--env-kwargs")
    try:
        return gym.make(cfg.env, **kwargs)
    except Exception as err:  # gymnasium raises several types for unknown or broken ids
        raise UsageError(f"--env {cfg.env}: cannot make it ({err})") from err


def _env_problem(cfg: TrainConfig) -> Problem:
    import gymnasium as gym

    import lfd_torch.envs  # noqa: F401  (registers lfd/ ids)

    if cfg.demos is None:
        raise UsageError(
            f"--env {cfg.env} needs --demos FILE.npz or a Minari dataset (expert Transitions)"
        )
    env = make_env(cfg)
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise UsageError(f"--env {cfg.env}: needs a Discrete action space, has {env.action_space}")
    obs = env.observation_space
    n_states = int(obs.n) if isinstance(obs, gym.spaces.Discrete) else None
    n_actions = int(env.action_space.n)
    obs_dim = None if n_states is not None else int(np.prod(obs.shape))
    if obs_dim is not None and cfg.features != "tabular":
        raise UsageError(
            f"--features {cfg.features} needs a tabular env; {cfg.env} observes vectors, which "
            "score functions take as they are (leave out --features)"
        )
    expert = first_episodes(load_demos(cfg.demos, n_states, n_actions, obs_dim), cfg)
    nonexpert = _env_nonexpert(cfg, env, n_states, n_actions, obs_dim)
    if nonexpert is not None and nonexpert.states.dtype != expert.states.dtype:
        nonexpert = dataclasses.replace(
            nonexpert,
            states=nonexpert.states.to(expert.states.dtype),
            next_states=nonexpert.next_states.to(expert.states.dtype),
        )
    model = getattr(env.unwrapped, "mdp", None)
    return Problem(
        expert=expert,
        transitions=expert + nonexpert if nonexpert is not None else expert,
        n_actions=n_actions,
        gamma=cfg.gamma,
        n_states=n_states,
        mdp=model if isinstance(model, TabularMDP) else None,
        coords=getattr(env.unwrapped, "coords", None),
        env=env,
        obs_dim=obs_dim,
    )


def _env_nonexpert(
    cfg: TrainConfig, env: Any, n_states: int | None, n_actions: int, obs_dim: int | None
) -> Transitions | None:
    """D_NE on an env (SPEC section 10): ``--nonexpert-demos``, else L_NE episodes of at most
    H_NE steps of the uniform random policy from the env's reset distribution (none when
    L_NE = 0). Seeded by ``--seed``, so the same run draws the same D_NE."""
    if cfg.nonexpert_demos is not None:
        return load_demos(cfg.nonexpert_demos, n_states, n_actions, obs_dim, "--nonexpert-demos")
    if cfg.nonexpert_trajectories == 0:
        return None
    from lfd_torch.data import sample_env

    def uniform(obs: Any, rng: np.random.Generator) -> int:
        return int(env.action_space.start) + int(rng.integers(n_actions))

    rng = np.random.default_rng([cfg.seed, 1])  # a stream of its own, apart from training
    return sample_env(
        env,
        uniform,
        n_trajectories=cfg.nonexpert_trajectories,
        horizon=cfg.nonexpert_horizon,
        rng=rng,
    )


def make_problem(cfg: TrainConfig) -> Problem:
    problem = _garnet_problem(cfg) if cfg.env == GARNET_ENV else _env_problem(cfg)
    if cfg.transfer_seed is not None or cfg.transfer_gamma is not None:
        # the target of docs/spec.md section 9, built once: scored by fit_problem, saved by run
        problem.transfer = problem.garnet.transferred(
            seed=cfg.transfer_seed, gamma=cfg.transfer_gamma
        )
    if cfg.transfer_env_kwargs.strip():
        if problem.obs_dim is None:
            raise UsageError(
                f"--transfer-env-kwargs scores a run on a task with vector observations; {cfg.env}"
                " has tabular states (a tabular env's dynamics are set when it is made: change "
                "them with --env-kwargs and --demos of that env)"
            )
        problem.transfer_env = make_transfer_env(cfg)
    return problem


def _json_object(text: str, flag: str) -> dict[str, Any]:
    try:
        value = json.loads(text) if text.strip() else {}
    except json.JSONDecodeError as err:
        raise UsageError(f"{flag} {text!r} is not JSON ({err})") from err
    if not isinstance(value, dict):
        raise UsageError(f"{flag} must be a JSON object, got {text!r}")
    return value


def make_transfer_env(cfg: TrainConfig) -> Any:
    """``--env`` made with ``--env-kwargs`` and changed by ``--transfer-env-kwargs``
    (:func:`lfd_torch.envs.changes.make_changed_env`), every fault one :class:`UsageError`."""
    from lfd_torch.envs.changes import make_changed_env

    changes = _json_object(cfg.transfer_env_kwargs, "--transfer-env-kwargs")
    try:
        return make_changed_env(cfg.env, changes, **_json_object(cfg.env_kwargs, "--env-kwargs"))
    except Exception as err:  # the env's own refusals too (gymnasium raises several types)
        raise UsageError(f"--transfer-env-kwargs {cfg.transfer_env_kwargs}: {err}") from err


# ------------------------------------------------------------------------------------ learner
def make_features(cfg: TrainConfig, problem: Problem) -> StateFeatures:
    """The run's basis: one-hot, RBF or raw coordinates over states; raw observations otherwise."""
    if problem.obs_dim is not None:
        if normalizes_obs(cfg):
            d_r = problem.transitions
            return ObservationFeatures.standardized(torch.cat([d_r.states, d_r.next_states]))
        return ObservationFeatures(problem.obs_dim)
    if cfg.features == "tabular":
        assert problem.n_states is not None
        return TabularFeatures(problem.n_states)
    if problem.coords is None:
        raise UsageError(f"--features {cfg.features} needs state coordinates (the env has none)")
    return (
        RBFFeatures(problem.coords) if cfg.features == "rbf" else CoordinateFeatures(problem.coords)
    )


def task_defaults(cfg: TrainConfig) -> dict[str, Any]:
    """The settings chosen for the task of an ``--score mlp`` run
    (:data:`lfd_torch.envs.reference.MLP_TASK_DEFAULTS`); none for another score or task."""
    from lfd_torch.envs.reference import MLP_TASK_DEFAULTS

    return dict(MLP_TASK_DEFAULTS.get(cfg.env, {})) if cfg.score == "mlp" else {}


def mlp_activation(cfg: TrainConfig) -> Activation:
    """``--activation``, else the task's, else relu."""
    if cfg.activation is not None:
        return cfg.activation
    chosen = task_defaults(cfg).get("activation", "relu")
    if chosen not in get_args(Activation):
        raise ValueError(f"MLP_TASK_DEFAULTS[{cfg.env!r}]: unknown activation {chosen!r}")
    return cast(Activation, chosen)


def normalizes_obs(cfg: TrainConfig) -> bool:
    """``--[no-]normalize-obs``, else the task's, else off."""
    if cfg.normalize_obs is not None:
        return cfg.normalize_obs
    return bool(task_defaults(cfg).get("normalize_obs", False))


def make_score(cfg: TrainConfig, features: StateFeatures, n_actions: int) -> ScoreFunction:
    if cfg.score == "mlp":
        hidden = _hidden(cfg)
        generator = torch.Generator().manual_seed(cfg.seed)
        return MLPScore(
            features, n_actions, hidden=hidden, activation=mlp_activation(cfg), generator=generator
        )
    return LinearScore(features, n_actions)


def _hidden(cfg: TrainConfig) -> tuple[int, ...]:
    try:
        hidden = tuple(int(h) for h in cfg.hidden.split(",") if h.strip())
    except ValueError as err:
        raise UsageError(f"--hidden {cfg.hidden!r}: expected widths like 64,64") from err
    if hidden and min(hidden) < 1:
        raise UsageError(f"--hidden {cfg.hidden!r}: every width must be >= 1, e.g. 64,64")
    return hidden


def _tree_input(problem: Problem) -> StateFeatures:
    """What trees split on: the grid coordinates (paper), else the observations or the index."""
    if problem.obs_dim is not None:
        return ObservationFeatures(problem.obs_dim)
    if problem.coords is not None:
        return CoordinateFeatures(problem.coords)
    assert problem.n_states is not None
    return CoordinateFeatures(np.arange(problem.n_states)[:, None])


def make_trainer(
    cfg: TrainConfig, problem: Problem, logger: RunLogger, step1: Any | None = None
) -> Any:
    """The learner ``cfg`` names, wired to the run's basis, logger, seed and device. ``step1``
    is a fitted :class:`~lfd_torch.trainers.base.FitResult` on the same data to build on instead of
    refitting it: CSI's step 1, or linear RCAL's Classif warm start."""
    import lfd_torch.trainers as T

    tabular_only = cfg.algo in ("scirl", *TRAJECTORY_MATCHING) or cfg.score == "boosted"
    if problem.obs_dim is not None and tabular_only:
        what = "--score boosted" if cfg.score == "boosted" else f"--algo {cfg.algo}"
        raise UsageError(
            f"{what} needs integer states (a tabular env); {cfg.env} observes vectors: use "
            "--algo classif, rcal, csi or tree with --score mlp or linear"
        )

    common: dict[str, Any] = {
        "seed": cfg.seed,
        "device": cfg.device,
        "logger": logger,
        "progress": False if cfg.no_progress else None,
    }
    optim: dict[str, Any] = {
        **resolved_optim(cfg),
        "batch_size": cfg.batch_size,
        "patience": cfg.patience,
    }
    if cfg.constraint and not trains_rcal(cfg):
        raise UsageError(
            f"--constraint applies to RCAL (--algo rcal, or csi with --csi-score rcal), not to "
            f"--algo {cfg.algo}"
        )
    if cfg.algo == "tree":
        return T.TreeTrainer(features=_tree_input(problem), **common)
    if cfg.algo == "scirl":
        return T.SCIRLTrainer(
            features=make_features(cfg, problem),
            # str flags of these choices (argparse and the trainer check them)
            expert_mu=cfg.expert_mu,
            reward_features=cfg.reward_features,
            **optim,
            **common,
        )

    if cfg.algo in TRAJECTORY_MATCHING:
        cls = {"proj": T.ProjTrainer, "mwal": T.MWALTrainer, "mmp": T.MMPTrainer}[cfg.algo]
        return cls(
            features=make_features(cfg, problem),
            n_iterations=cfg.solver_iterations,
            reward_features=cfg.reward_features,
            expert_mu=cfg.expert_mu,
            lspi_ridge=cfg.lspi_ridge,
            **common,
        )

    extra = parse_constraints(cfg, problem)
    state_only = ("state_only_reward", "state_only_pairs")
    if problem.obs_dim is not None and any(c.name in state_only for c, _ in extra):
        raise UsageError(
            "--constraint state-only needs integer states: on vector observations a state-only "
            "reward is a parametrisation (a reward head that sees the observation only), not a "
            "penalty on J*Q"
        )
    lam = rcal_lam(cfg)

    def score_learner(kind: str) -> Any:
        if cfg.score == "boosted":
            return T.BoostedRCALTrainer(
                features=_tree_input(problem),
                lam=lam if kind == "rcal" else 0.0,
                extra_constraints=extra if kind == "rcal" else (),
                steps=optim["steps"],
                max_depth=cfg.boost_depth,
                **common,
            )
        score = make_score(cfg, make_features(cfg, problem), problem.n_actions)
        if kind == "classif":
            return T.ClassifTrainer(score=score, **optim, **common)
        warm = step1 if cfg.algo == "rcal" else None
        return T.RCALTrainer(
            score=score,
            lam=lam,
            extra_constraints=extra,
            warm_start=warm,
            finetune_lr=rcal_lr(cfg),
            **optim,
            **common,
        )

    if cfg.algo in ("classif", "rcal"):
        return score_learner(cfg.algo)
    # CSI: step 1 a score learner, step 2 a head
    head = csi_head(cfg, problem)
    if problem.obs_dim is not None:
        if head not in ("exact", "mlp", "value"):
            raise UsageError(
                f"--csi-head {head}: on vector observations CSI's reward is exact (J* of the "
                "Q-network on each transition), value (its max over actions) or the MLP head "
                "(mlp)"
            )
        if head in ("exact", "value") and cfg.score != "mlp":
            raise UsageError(
                f"--csi-head {head} on vector observations reads a Q-network: use --score mlp, "
                "or --csi-head mlp"
            )
    elif head == "exact" and not (cfg.known_dynamics and problem.mdp is not None):
        raise UsageError("--csi-head exact needs the model: use --known-dynamics on a model env")
    head_input = _tree_input(problem) if head == "tree" else make_features(cfg, problem)
    head_kwargs: dict[str, Any] = {}
    if head == "mlp":
        head_kwargs["hidden"] = _hidden(cfg)
        head_kwargs["activation"] = mlp_activation(cfg)
    return T.CSITrainer(
        score_trainer=score_learner(cfg.csi_score),
        head=head,
        features=head_input,
        head_kwargs=head_kwargs,
        heuristic=cfg.csi_heuristic,
        step1=step1 if cfg.algo == "csi" else None,
        **common,
    )


# ------------------------------------------------------------------------------------ evaluation
class Evaluator:
    """Scores policies and rewards on the true model (the learner never sees it)."""

    def __init__(self, mdp: TabularMDP | None) -> None:
        self.mdp = mdp
        self.v_expert = None if mdp is None else expert_value(mdp)
        # V^pi by the fastest exact evaluation (fast_method: on CPU above 256 states with gamma
        # <= 0.95, the CSR sweeps; V^pi to the same 1e-11 tolerance as torch's sweeps;
        # docs/benchmarks.md has the speed-up and how T moved)
        self.method: EvalMethod = "auto" if mdp is None else fast_method(mdp)

    def policy(self, pi: torch.Tensor) -> dict[str, float]:
        if self.mdp is None:
            return {}
        t = normalized_error(self.mdp, pi.cpu(), v_expert=self.v_expert, method=self.method)
        return {"T": float(t)}

    def reward(self, reward: torch.Tensor) -> float:
        assert self.mdp is not None
        r = reward.detach().cpu().to(torch.float64)
        t = normalized_error_of_reward(self.mdp, r, v_expert=self.v_expert, method=self.method)
        return float(t)

    def output(self, result: Any) -> float:
        """``T`` of a fit's output on this model: an IRL reward re-optimised exactly here, else
        the learned policy used as it is (Proj and MWAL: their reward, not their mixture). On
        a changed model this is the transfer score ``T'`` (docs/spec.md section 9)."""
        if result.reward is not None:
            return self.reward(result.reward)
        return self.policy(result.policy)["T"]


def rollout_returns(
    env: Any, act: Callable[[Any], int], episodes: int, seed: int, max_steps: int = 100_000
) -> np.ndarray:
    """Undiscounted episode returns of ``act`` in ``env``, reset seeds ``seed .. seed +
    episodes - 1``. An episode that neither terminates nor truncates stops after ``max_steps``
    (an env without a time limit would otherwise never end)."""
    out = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, done, t = 0.0, False, 0
        while not done and t < max_steps:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done, t = terminated or truncated, t + 1
        out.append(total)
    return np.asarray(out, dtype=np.float64)


def random_returns(env: Any, episodes: int, seed: int) -> np.ndarray:
    """The uniform random policy's returns on the same evaluation seeds (its own action RNG)."""
    rng = np.random.default_rng(seed)
    n, start = int(env.action_space.n), int(env.action_space.start)
    return rollout_returns(env, lambda obs: start + int(rng.integers(n)), episodes, seed)


def score_policy(
    cfg: TrainConfig, env: Any, act: Callable[[Any], int]
) -> tuple[dict[str, float], np.ndarray]:
    """Returns of ``act`` in ``env`` over ``--eval-episodes`` held-out seeds, with the normalised
    score ``(R - R_random) / (R_expert - R_random)`` when the expert's return is known (SPEC
    section 10). ``(metrics, per-episode returns)``."""
    from lfd_torch.envs.reference import expert_return

    seed = eval_seed(cfg)
    returns = rollout_returns(env, act, cfg.eval_episodes, seed)
    rand = random_returns(env, cfg.eval_episodes, seed)
    metrics = {
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "random_return_mean": float(rand.mean()),
    }
    r_expert = cfg.expert_return if cfg.expert_return is not None else expert_return(cfg.env)
    if r_expert is not None:
        metrics["expert_return_mean"] = float(r_expert)
        if r_expert != metrics["random_return_mean"]:
            metrics["normalized_score"] = (metrics["return_mean"] - float(rand.mean())) / (
                float(r_expert) - float(rand.mean())
            )
    return metrics, returns


# ------------------------------------------------------------------------------------ run dir
def default_out(cfg: TrainConfig) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", f"{cfg.env.replace('/', '-')}__{cfg.algo}__{cfg.seed}__{stamp}")


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def fit_problem(
    cfg: TrainConfig,
    problem: Problem,
    logger: RunLogger | None = None,
    evaluator: Evaluator | None = None,
    step1: Any | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Train the learner ``cfg`` names on ``problem`` and score it: ``(FitResult, metrics)``.

    ``T`` is the criterion of the policy (IL) or of the re-optimised reward (IRL, with
    ``T_policy`` / ``T_mixture`` for the policies they also output); without a model, rollout
    returns on held-out seeds (``eval_returns``: the per-episode list). The experiment runner
    calls this once per algorithm on one shared problem.
    """
    logger = logger or RunLogger(None)
    trainer, batch, model = _fit_inputs(cfg, problem, logger, step1)
    evaluator = evaluator or Evaluator(problem.mdp)
    result = trainer.fit(batch, mdp=model, evaluate=evaluator.policy)
    return result, _scored(cfg, problem, trainer, result, logger, evaluator)


def fit_problems(
    cfgs: list[TrainConfig],
    problems: list[Problem],
    evaluators: list[Evaluator],
    step1s: list[Any | None] | None = None,
) -> list[tuple[Any, dict[str, Any]]]:
    """:func:`fit_problem` of each ``(cfgs[i], problems[i])``, the gradient learners' loops
    run as one batched program where they can share one
    (:func:`lfd_torch.trainers.batched.fit_many`): the same results, to rounding, except where
    rounding changes a normalised subgradient's path (linear RCAL's sampled penalty: see
    docs/benchmarks.md). No logger."""
    from lfd_torch.trainers.batched import fit_many

    step1s = [None] * len(cfgs) if step1s is None else step1s
    logger = RunLogger(None)
    inputs = [_fit_inputs(c, p, logger, s) for c, p, s in zip(cfgs, problems, step1s, strict=True)]
    results = fit_many(
        [t for t, _, _ in inputs],
        [b for _, b, _ in inputs],
        mdps=[m for _, _, m in inputs],
        evaluates=[e.policy for e in evaluators],
    )
    return [
        (r, _scored(c, p, t, r, logger, e))
        for c, p, (t, _, _), r, e in zip(cfgs, problems, inputs, results, evaluators, strict=True)
    ]


def _fit_inputs(
    cfg: TrainConfig, problem: Problem, logger: RunLogger, step1: Any | None
) -> tuple[Any, Any, TabularMDP | None]:
    """The trainer, its :class:`~lfd_torch.data.Batch` and the model it may see."""
    from lfd_torch.trainers import Batch

    trainer = make_trainer(cfg, problem, logger, step1=step1)
    batch = Batch(
        problem.expert, problem.transitions, problem.n_actions, problem.gamma, problem.n_states
    )
    model = problem.mdp if (cfg.known_dynamics and problem.mdp is not None) else None
    return trainer, batch, model


def _scored(
    cfg: TrainConfig,
    problem: Problem,
    trainer: Any,
    result: Any,
    logger: RunLogger,
    evaluator: Evaluator,
) -> dict[str, Any]:
    """The metrics of a fitted ``result``: T on the true model, rollouts, transfer, RL."""
    metrics = dict(result.metrics)
    if result.reward is not None and problem.mdp is not None:
        # IRL: the paper's T re-optimises the learned reward exactly with the true model
        metrics["T"] = evaluator.reward(result.reward)
        logger.scalar("eval/T", metrics["T"], trainer.log_offset + trainer.gradient_steps())
    outcome = getattr(getattr(trainer, "last_run", None), "outcome", None)
    if outcome is not None and outcome.weights is not None and problem.mdp is not None:
        # Proj / MWAL output a mixture: draw one iterate per episode with these weights. Its
        # value is the weighted sum of the iterates' values, so T_mixture = sum_i w_i T(pi_i)
        # (the expert is optimal: V_E >= V^pi_i everywhere). The state-wise average policy,
        # a different (stationary) policy, is what policy.npy holds: T_mixture_stationary.
        metrics["T_mixture"] = sum(
            float(w) * evaluator.policy(pi)["T"]
            for w, pi in zip(outcome.weights, outcome.policies, strict=True)
        )
        logger.scalar(
            "eval/T_mixture", metrics["T_mixture"], trainer.log_offset + trainer.gradient_steps()
        )
    if problem.mdp is None and problem.env is not None and result.score is not None:
        score = result.score
        # the data hold Discrete observations and actions shifted to [0, n) (sample_env); the
        # env takes and gives them from its spaces' start
        action_start = int(problem.env.action_space.start)
        obs_start = int(problem.env.observation_space.start) if problem.n_states is not None else 0

        def act_on_index(obs: Any) -> int:
            x = torch.as_tensor(np.asarray(obs)).reshape(1) - obs_start
            with torch.no_grad():
                return int(score(x).argmax(-1)) + action_start

        # on vector observations the policy lfd_torch.runs.load_policy rebuilds from the run
        act: Callable[[Any], int] = (
            act_on_index if problem.n_states is not None else GreedyPolicy(score, action_start)
        )

        scored, returns = score_policy(cfg, problem.env, act)
        metrics.update(scored, eval_returns=returns.tolist())
        if problem.transfer_env is not None:  # the policy as it is, on the changed dynamics
            moved = rollout_returns(problem.transfer_env, act, cfg.eval_episodes, eval_seed(cfg))
            metrics["transfer_return_mean"] = float(moved.mean())
            metrics["transfer_return_std"] = float(moved.std())
    if problem.transfer is not None:
        metrics["T_transfer"] = transfer_score(problem.transfer, result)
    if result.reward_model is not None and reoptimises(cfg, problem):
        # the reward scored without a model: re-optimised by an RL agent, its true return
        from lfd_torch.rewards import reoptimise

        seconds = 0.0  # DQN's training, on each env
        # on the task, then (--transfer-env-kwargs) on the changed dynamics: a new agent there
        where = [("reward_return", lambda: make_env(cfg), problem.env)]
        if problem.transfer_env is not None:
            where.append(
                ("transfer_reward_return", lambda: make_transfer_env(cfg), problem.transfer_env)
            )
        for key, make, target in where:
            start = time.perf_counter()
            agent = reoptimise(
                make,
                result.reward_model,
                task=cfg.env,
                steps=cfg.rl_steps,
                gamma=cfg.gamma,  # the discount the reward was learned for
                seed=cfg.seed,
            )
            seconds += time.perf_counter() - start
            start_action = int(target.action_space.start)

            def agent_act(obs: Any, agent: Any = agent, start_action: int = start_action) -> int:
                return int(agent.predict(obs, deterministic=True)[0]) + start_action

            returns = rollout_returns(target, agent_act, cfg.eval_episodes, eval_seed(cfg))
            metrics[f"{key}_mean"] = float(returns.mean())
            metrics[f"{key}_std"] = float(returns.std())
        metrics["rl_seconds"] = seconds
    return metrics


def reoptimises(cfg: TrainConfig, problem: Problem) -> bool:
    """Whether the run re-optimises its learned reward with DQN: ``--reoptimise``, by default
    for CSI on an env without a model."""
    if cfg.reoptimise is not None:
        return cfg.reoptimise
    return cfg.algo == "csi" and problem.mdp is None and problem.env is not None


def transfer_score(target: Any, result: Any) -> float:
    """``T'`` on the target Garnet: :meth:`Evaluator.output` on its model."""
    return Evaluator(target.mdp).output(result)


def csi_head(cfg: TrainConfig, problem: Problem) -> CSIHead:
    """CSI's step 2: ``cfg.csi_head``, else ``exact`` when the learner sees a model or when an
    MLP Q-network sees vector observations (J* of the Q-network on each transition: no
    regression), ``mlp`` for another score on vector observations, else ``ridge``."""
    if cfg.csi_head is not None:
        return cfg.csi_head
    if problem.obs_dim is not None:  # a Q-network: its J* on transitions; else regressed
        return "exact" if cfg.score == "mlp" else "mlp"
    return "exact" if cfg.known_dynamics and problem.mdp is not None else "ridge"


def resolved_optim(cfg: TrainConfig) -> dict[str, Any]:
    """``optimizer``, ``steps``, ``lr`` and ``weight_decay`` of the run: the flags, else the
    defaults of its score function (:func:`lfd_torch.trainers.base.optim_defaults`: Adam for
    ``--score mlp``, the authors' normalised subgradient otherwise)."""
    from lfd_torch.trainers.base import LINEAR_DEFAULTS, NEURAL_DEFAULTS, default_lr

    defaults = NEURAL_DEFAULTS if cfg.score == "mlp" else LINEAR_DEFAULTS
    optimizer = cfg.optimizer or defaults.optimizer
    decay = defaults.weight_decay if optimizer == "adam" else 0.0
    return {
        "optimizer": optimizer,
        "steps": defaults.steps if cfg.steps is None else cfg.steps,
        "lr": default_lr(optimizer) if cfg.lr is None else cfg.lr,
        "weight_decay": decay if cfg.weight_decay is None else cfg.weight_decay,
    }


def trains_rcal(cfg: TrainConfig) -> bool:
    """Whether the run fits RCAL: ``--algo rcal``, or CSI with RCAL as its step 1."""
    return cfg.algo == "rcal" or (cfg.algo == "csi" and cfg.csi_score == "rcal")


def runs_rcal_loop(cfg: TrainConfig) -> bool:
    """Whether the run trains RCAL's torch loop (RCAL, or CSI's RCAL step; not boosted)."""
    return trains_rcal(cfg) and cfg.score != "boosted"


def rcal_lr(cfg: TrainConfig) -> float | None:
    """Adam's learning rate of RCAL's own steps: ``--rcal-lr``, else a tenth of the run's
    ``lr`` (:meth:`lfd_torch.trainers.RCALTrainer.loop_lr`); None for the subgradient, which
    takes ``lr`` in both phases, and for runs without RCAL's loop."""
    from lfd_torch.trainers.rcal import FINETUNE_LR_DIVISOR

    optim = resolved_optim(cfg)
    if not runs_rcal_loop(cfg) or optim["optimizer"] != "adam":
        return None
    return optim["lr"] / FINETUNE_LR_DIVISOR if cfg.rcal_lr is None else cfg.rcal_lr


def eval_seed(cfg: TrainConfig) -> int:
    """The reset seed of the first evaluation episode: ``--eval-seed``, else 1,000,000 +
    ``--seed``, far from the seeds that drew the training data (small integers and the
    ``rng.integers`` draws of :func:`~lfd_torch.data.sample_env` alike rarely land there)."""
    return 1_000_000 + cfg.seed if cfg.eval_seed is None else cfg.eval_seed


def resolved_reoptimise(cfg: TrainConfig, problem: Problem) -> dict[str, Any]:
    """``reoptimise`` and ``rl_steps`` as the run uses them, for a run that learns a reward on
    an env (CSI; or any run given ``--reoptimise``): whether DQN re-optimises it and for how many
    steps (rl-zoo3's for the task unless ``--rl-steps``). Other runs keep the flags as given."""
    if cfg.algo != "csi" and cfg.reoptimise is None:
        return {}
    if not reoptimises(cfg, problem) or problem.obs_dim is None:
        # only CSI on vector observations learns a reward model for DQN (a tabular env's
        # reward is a table, scored with no agent)
        return {"reoptimise": False}
    from lfd_torch.rewards import dqn_steps

    return {"reoptimise": True, "rl_steps": dqn_steps(cfg.env, cfg.rl_steps)}


def resolve(cfg: TrainConfig, problem: Problem, out: Path) -> TrainConfig:
    """``cfg`` with the defaults the run chose written out (``config.json``): the run directory,
    the optimiser, its steps and ``lr``, RCAL's lambda, the evaluation seed, the activation and
    the observation scaling (the task's, :func:`task_defaults`) and, for CSI, the head and
    whether DQN re-optimises the reward, for how many steps (``logdir`` None stays None: the
    run directory, wherever it is). Fed back with another ``out`` it reproduces the run."""
    return dataclasses.replace(
        cfg,
        out=str(out),
        **resolved_optim(cfg),
        # the lambda RCAL ran with: --constraint l1:W folded into lam (fed back, the same run)
        lam=rcal_lam(cfg),
        constraint=type(cfg.constraint)(
            c for c in cfg.constraint if _split_constraint(c)[0] != "l1"
        ),
        rcal_lr=rcal_lr(cfg),
        eval_seed=eval_seed(cfg) if problem.env is not None else cfg.eval_seed,
        csi_head=csi_head(cfg, problem) if cfg.algo == "csi" else cfg.csi_head,
        **resolved_reoptimise(cfg, problem),
        activation=mlp_activation(cfg),
        normalize_obs=normalizes_obs(cfg),
    )


MAX_N_DIMS = 9
"""The grid dimension beyond which a size estimate is not made (10^9 states); every Garnet run
is also held to ``--memory-budget`` by :func:`garnet_cost`."""

RUNTIME_BYTES = 350 * 2**20
"""Python, torch and the application before the Garnet (measured: about 0.35 GB)."""

SOLVE_SECONDS_PER_STATE = 2e-5
"""About one exact solve's seconds per state (d = 5, 100,000 states: 1.3 s on 2 CPU cores)."""

LONG_RUN_SECONDS = 60.0
"""A Garnet run estimated to take longer prints its estimate on stderr before it starts."""

STEP_SECONDS_PER_PAIR = 4e-7
"""About one optimisation step's seconds per state-action pair (linear RCAL at d = 3)."""


def garnet_cost(cfg: TrainConfig) -> tuple[float, float]:
    """A Garnet run's estimated peak memory (bytes) and seconds, from its size alone: the
    Garnet (``S x A x B`` successors and probabilities, the expert's Q), the score's
    parameters and their copies (tabular: ``S x A``), an RBF basis tabled once (``S x S/2``),
    and the exact solves (the expert's, the evaluations, Proj/MWAL/MMP's). An order of
    magnitude, for refusing a run that cannot fit, not a measurement."""
    s, a, b = 10**cfg.n_dims, 5, 5
    # successors and probabilities, the expert's Q and its copies, and make_garnet's draws
    # (float64 [S, A, B, d] offsets and an int64 copy) while it builds them
    garnet = s * a * b * 16 + s * a * 8 * 6 + 2 * s * a * b * cfg.n_dims * 8
    k = s if cfg.features == "tabular" else (s // 2 if cfg.features == "rbf" else cfg.n_dims)
    basis = s * k * 8 if cfg.features == "rbf" else 0
    params = k * a * 8 * 8
    solves = 3 + (cfg.solver_iterations + 2 if cfg.algo in TRAJECTORY_MATCHING else 0)
    seconds = solves * SOLVE_SECONDS_PER_STATE * s
    if cfg.algo not in ("tree", *TRAJECTORY_MATCHING):  # the gradient steps over the S x A table
        seconds += (cfg.steps or 300) * s * a * STEP_SECONDS_PER_PAIR
    return RUNTIME_BYTES + garnet + basis + params, seconds


MAX_NETWORK_PARAMETERS = 50_000_000
"""The largest MLP (in parameters) a run builds, about 200 MB of float32 weights."""

MAX_TRANSITIONS = 10**7
"""The most transitions a sampled data set (L x H) may hold."""


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def check_config(cfg: TrainConfig) -> None:
    """Refuse flags that cannot make a run, before any work (one line each)."""
    for name in (
        "gamma",
        "lam",
        "lr",
        "rcal_lr",
        "weight_decay",
        "transfer_gamma",
        "expert_return",
    ):
        value = getattr(cfg, name)
        if value is not None and not np.isfinite(value):
            raise UsageError(f"--{name.replace('_', '-')} {value}: must be a finite number")
    if not 0 <= cfg.gamma < 1:
        raise UsageError(f"--gamma {cfg.gamma}: must be in [0, 1)")
    if cfg.lam is not None and cfg.lam < 0:
        raise UsageError(f"--lam {cfg.lam}: must be >= 0")
    if cfg.lr is not None and cfg.lr <= 0:
        raise UsageError(f"--lr {cfg.lr}: must be > 0")
    if cfg.lam is not None and any(_split_constraint(c)[0] == "l1" for c in cfg.constraint):
        raise UsageError(
            f"--lam {cfg.lam} and --constraint l1 both set RCAL's lambda; give one of them"
        )
    if cfg.lr is not None and cfg.lr > 1e6:
        raise UsageError(f"--lr {cfg.lr}: too large for a step size (at most 1e6)")
    if cfg.rcal_lr is not None and not 0 < cfg.rcal_lr <= 1e6:
        raise UsageError(f"--rcal-lr {cfg.rcal_lr}: must be > 0 and at most 1e6")
    if cfg.seed < 0:
        raise UsageError(f"--seed {cfg.seed}: must be >= 0 (numpy takes no negative seeds)")
    if cfg.eval_seed is not None and cfg.eval_seed < 0:
        raise UsageError(
            f"--eval-seed {cfg.eval_seed}: must be >= 0 (the first reset seed of the evaluation)"
        )
    if cfg.threads < 0:
        raise UsageError(f"--threads {cfg.threads}: must be >= 0 (0: torch's default)")
    if cfg.patience is not None and cfg.patience < 1:
        raise UsageError(f"--patience {cfg.patience}: must be >= 1 (leave it out: no early stop)")
    if not (np.isfinite(cfg.memory_budget) and cfg.memory_budget > 0):
        raise UsageError(f"--memory-budget {cfg.memory_budget}: must be a number of GiB > 0")
    if cfg.env == GARNET_ENV and not 1 <= cfg.n_dims <= MAX_N_DIMS:
        raise UsageError(
            f"--n-dims {cfg.n_dims}: must be 1 to {MAX_N_DIMS} (N_S = 10^d states; every size "
            "is also held to --memory-budget)"
        )
    if cfg.env == GARNET_ENV:
        need, seconds = garnet_cost(cfg)
        if need > cfg.memory_budget * 2**30:
            raise UsageError(
                f"--n-dims {cfg.n_dims} --features {cfg.features} --algo {cfg.algo}: about "
                f"{need / 2**30:,.1f} GiB and {_duration(seconds)} by its size estimate, over "
                f"--memory-budget {cfg.memory_budget:g} GiB; raise --memory-budget if the "
                "machine has the memory, or choose a smaller --n-dims or the tabular basis"
            )
        if seconds > LONG_RUN_SECONDS:  # within the budget but long: say so before starting
            print(
                f"note: --n-dims {cfg.n_dims} --features {cfg.features} --algo {cfg.algo}: about "
                f"{need / 2**30:,.1f} GiB and {_duration(seconds)} by its size estimate",
                file=sys.stderr,
            )
    for flag, count, horizon in (
        ("expert", cfg.expert_trajectories, cfg.expert_horizon),
        ("nonexpert", cfg.nonexpert_trajectories, cfg.nonexpert_horizon),
    ):
        if count * horizon > MAX_TRANSITIONS:
            raise UsageError(
                f"--{flag}-trajectories x --{flag}-horizon = {count * horizon:,} transitions: "
                f"more than {MAX_TRANSITIONS:,}"
            )
    if cfg.expert_trajectories < 1 or cfg.expert_horizon < 1:
        raise UsageError("--expert-trajectories and --expert-horizon must be >= 1")
    if cfg.score == "mlp":
        widths = [*_hidden(cfg)]
        sizes = [100, *widths, 10]
        params = sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:], strict=False))
        if params > MAX_NETWORK_PARAMETERS:
            raise UsageError(
                f"--hidden {cfg.hidden}: about {params:,} parameters, more than "
                f"{MAX_NETWORK_PARAMETERS:,}; choose narrower layers"
            )
    if cfg.device != "cpu":
        try:
            device = torch.device(cfg.device)
        except RuntimeError as err:
            raise UsageError(f"--device {cfg.device}: not a torch device ({err})") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise UsageError(f"--device {cfg.device}: CUDA is not available on this machine")
        if device.type not in ("cpu", "cuda"):
            raise UsageError(f"--device {cfg.device}: use cpu or cuda[:N]")
    if cfg.batch_size is not None and cfg.batch_size < 1:
        raise UsageError(
            f"--batch-size {cfg.batch_size}: must be >= 1 (leave it out for full-batch training)"
        )
    if cfg.batch_size is not None and cfg.patience is not None:
        raise UsageError("--patience needs full-batch training: leave out --batch-size")
    if cfg.batch_size is not None and (
        cfg.algo in ("tree", "scirl", *TRAJECTORY_MATCHING) or (cfg.score == "boosted")
    ):
        raise UsageError(
            f"--batch-size applies to gradient learners (classif, rcal, csi with --score linear "
            f"or mlp), not to --algo {cfg.algo} --score {cfg.score}"
        )
    if cfg.weight_decay is not None and cfg.weight_decay < 0:
        raise UsageError(f"--weight-decay {cfg.weight_decay}: must be finite and >= 0")
    if cfg.weight_decay and resolved_optim(cfg)["optimizer"] != "adam":
        raise UsageError("--weight-decay needs --optimizer adam (the subgradient takes none)")
    if cfg.steps is not None and cfg.steps < 0:
        raise UsageError(f"--steps {cfg.steps}: must be >= 0")
    if (cfg.transfer_seed is not None or cfg.transfer_gamma is not None) and cfg.env != GARNET_ENV:
        raise UsageError(
            "--transfer-seed and --transfer-gamma score a run exactly on a changed Garnet; "
            f"--env {cfg.env} has no model to change"
        )
    if cfg.transfer_env_kwargs.strip() and cfg.env == GARNET_ENV:
        raise UsageError(
            "--transfer-env-kwargs changes a Gymnasium task's dynamics; a Garnet changes with "
            "--transfer-seed (other dynamics) or --transfer-gamma"
        )
    if cfg.transfer_gamma is not None and not 0 <= cfg.transfer_gamma < 1:
        raise UsageError(f"--transfer-gamma {cfg.transfer_gamma}: must be in [0, 1)")
    if cfg.demo_episodes is not None and cfg.demo_episodes < 1:
        raise UsageError(f"--demo-episodes {cfg.demo_episodes}: must be >= 1")
    if cfg.demo_every < 1:
        raise UsageError(f"--demo-every {cfg.demo_every}: must be >= 1 (1 keeps every transition)")
    if cfg.demos is None and (cfg.demo_episodes is not None or cfg.demo_every != 1):
        raise UsageError(
            "--demo-episodes and --demo-every select from --demos FILE; without it the expert "
            "data are sampled (--expert-trajectories, --expert-horizon)"
        )
    if cfg.rl_steps is not None and cfg.rl_steps < 1:
        raise UsageError(f"--rl-steps {cfg.rl_steps}: must be >= 1")
    if cfg.reoptimise or (cfg.reoptimise is None and cfg.algo == "csi" and cfg.env != GARNET_ENV):
        import importlib.util

        if importlib.util.find_spec("stable_baselines3") is None:
            from lfd_torch.rewards import RL_EXTRA_MESSAGE

            raise UsageError(
                f"{RL_EXTRA_MESSAGE}; or pass --no-reoptimise to keep the reward unscored"
            )
    if cfg.eval_episodes < 1:
        raise UsageError(f"--eval-episodes {cfg.eval_episodes}: must be >= 1")
    if cfg.nonexpert_trajectories < 0 or cfg.nonexpert_horizon < 1:
        raise UsageError(
            "--nonexpert-trajectories must be >= 0 and --nonexpert-horizon >= 1, got "
            f"{cfg.nonexpert_trajectories} and {cfg.nonexpert_horizon}"
        )


def run(cfg: TrainConfig) -> dict[str, Any]:
    """Train, evaluate and write the run directory; returns the metrics. The run uses
    ``cfg.threads`` torch threads; the caller's setting is restored afterwards."""
    check_config(cfg)
    threads = torch.get_num_threads()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    try:
        return _run(cfg)
    finally:
        torch.set_num_threads(threads)


def _run(cfg: TrainConfig) -> dict[str, Any]:
    out = Path(cfg.out or default_out(cfg))
    if out.exists() and not (cfg.force and out.is_dir()):
        raise UsageError(f"--out {out}: already exists; choose another directory or pass --force")
    problem = make_problem(cfg)  # bad data is refused before anything is written
    if (cfg.reoptimise or cfg.rl_steps is not None) and not (
        cfg.algo == "csi" and problem.obs_dim is not None
    ):
        flag = "--reoptimise" if cfg.reoptimise else "--rl-steps"
        raise UsageError(
            f"{flag}: only CSI on vector observations learns a reward to re-optimise with DQN "
            f"(this run, --algo {cfg.algo} on {cfg.env}, scores its output with "
            + ("the model)" if problem.mdp is not None else "rollouts)")
        )
    # the parents this run makes, innermost first: a failed run removes them again
    made = [p for p in (out.parent, *out.parent.parents) if not p.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp makes it 0700; a run directory follows the umask
    logger = RunLogger(cfg.logdir or tmp)
    try:
        result, metrics = fit_problem(cfg, problem, logger)
        returns = metrics.pop("eval_returns", None)
        resolved = dataclasses.asdict(resolve(cfg, problem, out))
        _write_json(tmp / "config.json", resolved)
        _write_json(tmp / "metrics.json", metrics)
        if result.policy is not None:
            np.save(tmp / "policy.npy", result.policy.cpu().numpy())
        if result.reward is not None:
            np.save(tmp / "reward.npy", result.reward.detach().cpu().numpy())
        if problem.save_mdp is not None:
            problem.save_mdp(tmp / "mdp.npz")
        if problem.transfer is not None:
            problem.transfer.save(tmp / "mdp_transfer.npz")
        if result.score is not None:
            torch.save(result.score.state_dict(), tmp / "score.pt")
        if result.reward_model is not None:
            result.reward_model.save(tmp / "reward.pt")
        if returns is not None:  # per-episode returns, in the order of the evaluation seeds
            np.save(tmp / "eval_returns.npy", np.asarray(returns, dtype=np.float64))
        if "T" in metrics:
            logger.hparams(resolved, {"hparam/T": metrics["T"]})
        elif "return_mean" in metrics:
            logger.hparams(resolved, {"hparam/return_mean": metrics["return_mean"]})
        logger.close()
        if out.exists():  # --force: the old run goes only once the new one is complete
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            os.replace(out, old / out.name)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        logger.close()  # its writer thread must not write into the directory being removed
        shutil.rmtree(tmp, ignore_errors=True)
        for parent in made:
            try:
                parent.rmdir()
            except OSError:  # not empty: something else lives there now
                break
        raise
    metrics["out"] = str(out)
    return metrics


def summary_line(cfg: TrainConfig, metrics: dict[str, Any]) -> str:
    where = f"d={cfg.n_dims}, seed={cfg.seed}" if cfg.env == GARNET_ENV else f"seed={cfg.seed}"
    parts = [f"{cfg.algo} on {cfg.env} ({where})"]
    if "T" in metrics:
        parts.append(f"T={metrics['T']:.4f}")
    if "return_mean" in metrics:
        parts.append(f"return={metrics['return_mean']:.3f}±{metrics['return_std']:.3f}")
    if "normalized_score" in metrics:
        parts.append(f"normalized_score={metrics['normalized_score']:.3f}")
    if "reward_return_mean" in metrics:
        m, s = metrics["reward_return_mean"], metrics["reward_return_std"]
        parts.append(f"reward re-optimised: return={m:.3f}±{s:.3f}")
    if "transfer_return_mean" in metrics:
        m, s = metrics["transfer_return_mean"], metrics["transfer_return_std"]
        parts.append(f"changed dynamics: return={m:.3f}±{s:.3f}")
    if "transfer_reward_return_mean" in metrics:
        m, s = metrics["transfer_reward_return_mean"], metrics["transfer_reward_return_std"]
        parts.append(f"reward re-optimised there: return={m:.3f}±{s:.3f}")
    for key in ("T_policy", "T_mixture", "T_transfer"):
        if key in metrics:
            parts.append(f"{key}={metrics[key]:.4f}")
    if "train_accuracy" in metrics:
        parts.append(f"train_accuracy={metrics['train_accuracy']:.3f}")
    parts.append(f"{metrics['seconds']:.1f}s -> {metrics['out']}")
    return " | ".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    cfg = parse_config(argv)
    if threading.current_thread() is threading.main_thread():
        # SIGTERM (a scheduler, `kill`) unwinds like Ctrl-C: the hidden run directory is removed
        signal.signal(signal.SIGTERM, _terminate)
    try:
        metrics = run(cfg)
    except (UsageError, DataError, ValueError, FloatingPointError) as err:
        # FloatingPointError: the objective became NaN (its message says what to lower)
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a read-only or full --out, a vanished file: one line, nothing kept
        print(
            f"error: {err.strerror or err} ({err.filename or cfg.out}); check --out",
            file=sys.stderr,
        )
        return 2
    print(summary_line(cfg, metrics))
    return 0


def _terminate(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


if __name__ == "__main__":
    raise SystemExit(main())
