"""A trained policy back from its run directory.

``python -m lfd_torch.train --env CartPole-v1 ... --out RUN`` writes ``RUN/config.json`` (every
flag, resolved) and ``RUN/score.pt`` (the score function's state dict). :func:`load_policy`
rebuilds the score function from them and returns its greedy policy, the one the run scored::

    from lfd_torch.runs import load_policy

    policy = load_policy("RUN")
    action = policy(obs)  # an action of the env's space, as env.step takes it
    actions, _ = policy.predict(batch_of_obs)  # stable-baselines3's call, batched

This covers runs on vector observations (a Gymnasium env without a tabular model) of Classif,
RCAL and CSI with ``--score mlp`` or ``linear`` (CSI acts with its step-1 score) and of Tree.
Runs on integer states write the policy as a table, ``policy.npy``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lfd_torch.config import TrainConfig
from lfd_torch.features import ObservationFeatures
from lfd_torch.scores import ScoreFunction

__all__ = ["GreedyPolicy", "load_config", "load_policy", "load_score"]


RENAMED: dict[str, tuple[str, dict[str, str]]] = {"mu": ("expert_mu", {"mc": "monte-carlo"})}
"""Fields of older ``config.json`` files: old name -> (new name, old value -> new value)."""


def load_config(run: str | os.PathLike[str]) -> TrainConfig:
    """The :class:`~lfd_torch.config.TrainConfig` a run wrote to ``config.json`` (an older file's
    renamed fields, :data:`RENAMED`, under their new names)."""
    path = Path(run) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such file; is {run} a run directory of lfd_torch.train?"
        )
    try:
        raw = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not the JSON lfd_torch.train writes ({err})") from err
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object of the run's flags")
    for old, (new, values) in RENAMED.items():
        if old in raw and new not in raw:
            value = raw.pop(old)
            raw[new] = values.get(value, value) if isinstance(value, str) else value
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise ValueError(
            f"{path}: unknown fields {unknown}, from another lfd_torch version; delete them if "
            "this version has no such flags"
        )
    # list-valued flags are tuples in the config (argparse gives lists; both iterate the same)
    return TrainConfig(**raw)


def load_score(run: str | os.PathLike[str], env: Any = None) -> ScoreFunction:
    """The run's score function with its weights (``torch.load(weights_only=True)``), built on
    the observation size and action count of ``env`` (made from the run's ``--env`` and
    ``--env-kwargs`` when not given). Refuses runs it cannot rebuild, saying what to use."""
    from lfd_torch import train

    cfg = load_config(run)
    path = Path(run) / "score.pt"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such file; --algo {cfg.algo} runs write no score function (Proj, MWAL "
            "and MMP: reward.npy and policy.npy)"
        )
    if cfg.env == train.GARNET_ENV:
        raise ValueError(
            f"{run} is a Garnet run: its greedy policy is policy.npy (one action per state); "
            "docs/cli.md says how to rebuild its score function"
        )
    env = train.make_env(cfg) if env is None else env
    shape = getattr(env.observation_space, "shape", None)
    if shape is None or len(shape) != 1:
        raise ValueError(
            f"{run}: {cfg.env} does not observe vectors (observation space "
            f"{env.observation_space}); its greedy policy is policy.npy"
        )
    obs_dim, n_actions = int(shape[0]), int(env.action_space.n)
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # a truncated or foreign file: torch raises several types
        raise ValueError(f"{path}: not a state dict torch.load can read ({err})") from err
    shift = state.get("features.shift") if isinstance(state, dict) else None
    if isinstance(shift, torch.Tensor) and shift.numel() != obs_dim:
        raise ValueError(
            f"{run}: this env observes {obs_dim} values, the run's observed {shift.numel()}; "
            f"score it on {cfg.env} with the run's --env-kwargs"
        )
    if cfg.score == "mlp" and cfg.activation is None:
        # a config.json older than --activation: its network is ReLU, not the task's default of
        # today (a tanh network would load the same weights and act otherwise)
        cfg = dataclasses.replace(cfg, activation="relu")
    features = ObservationFeatures(obs_dim)  # shift and scale come back with the state dict
    score: ScoreFunction
    if cfg.algo == "tree":
        from lfd_torch.trainers import TreeScore

        score = TreeScore(None, features, n_actions)
    elif cfg.algo in ("classif", "rcal", "csi") and cfg.score in ("mlp", "linear"):
        try:
            score = train.make_score(cfg, features, n_actions)
        except (AttributeError, TypeError, ValueError, train.UsageError) as err:
            raise ValueError(
                f"{Path(run) / 'config.json'}: its network fields do not build one ({err})"
            ) from err
    else:
        raise ValueError(f"{run}: --algo {cfg.algo} --score {cfg.score} has no greedy score here")
    try:
        score.load_state_dict(state)
    except (RuntimeError, TypeError, KeyError, AttributeError) as err:
        raise ValueError(
            f"{path} does not fit the network of config.json on an env of {obs_dim} "
            f"observations and {n_actions} actions: {err}"
        ) from err
    return score.eval()


def _as_array(obs: Any) -> np.ndarray:
    """float64 observations from arrays, lists or tensors (on any device, with grad or not)."""
    if isinstance(obs, torch.Tensor):
        obs = obs.detach().cpu().numpy()
    return np.asarray(obs, dtype=np.float64)


class GreedyPolicy:
    """``argmax_a Q(obs, a)`` of a score function, in the env's action space (its ``start``
    added). ``policy(obs)`` takes one observation; :meth:`predict` a batch, as
    stable-baselines3's ``predict`` does. It is what ``python -m lfd_torch.train`` scores."""

    def __init__(self, score: ScoreFunction, action_start: int = 0) -> None:
        self.score, self.action_start = score, int(action_start)

    def __call__(self, obs: Any) -> int:
        x = _as_array(obs)
        if x.ndim != 1:
            raise ValueError(
                f"policy(obs) takes one observation, got shape {x.shape}; policy.predict takes "
                "a batch"
            )
        return int(self.predict(x)[0])

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """Greedy actions ``[N]`` for observations ``[N, obs_dim]`` (or one observation:
        then one action); ``state`` and ``episode_start`` are accepted and ignored (no memory),
        and the policy is greedy whatever ``deterministic`` says."""
        x = torch.as_tensor(_as_array(observation))
        single = x.ndim == 1
        with torch.no_grad():
            actions = self.score(x.reshape(1, -1) if single else x).argmax(-1).numpy()
        actions = actions + self.action_start
        return (actions[0] if single else actions), None


def load_policy(run: str | os.PathLike[str], env: Any = None) -> GreedyPolicy:
    """The greedy policy of a run on vector observations (:func:`load_score`), acting in the
    action space of ``env`` (by default the run's own env)."""
    from lfd_torch import train

    if env is None:
        env = train.make_env(load_config(run))
    return GreedyPolicy(load_score(run, env), int(getattr(env.action_space, "start", 0)))
