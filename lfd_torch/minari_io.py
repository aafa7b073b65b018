"""Minari datasets (Farama's standard offline-RL format) to and from :class:`Transitions`.

Needs the optional ``minari`` extra (``pip install "lfd_torch[minari]"``); ``minari`` is imported
only when one of these functions is called, so the rest of lfd_torch never needs it.

:func:`load_minari` reads a dataset that is already on this machine, given either its id (e.g.
``"cartpole/expert-v0"``, looked up under the local Minari root: ``$MINARI_DATASETS_PATH``, else
``~/.minari/datasets``) or the path of its directory. lfd_torch never downloads: fetch remote
datasets with ``minari download ID`` first. Each Minari episode (observations ``[T+1]``, actions,
terminations and truncations ``[T]``) becomes ``T`` transitions::

    states = observations[:-1]      next_states = observations[1:]
    actions = actions               steps = 0 .. T-1      trajectory_ids = episode index
    terminated = terminations       truncated = truncations

with the conventions of :func:`lfd_torch.data.sample_env`: ``Discrete(n, start)`` observations
become int64 indices shifted to ``[0, n)``; ``Box`` observations are flattened to float vectors
(float32 when the space is float32, float64 otherwise); actions must be ``Discrete(n, start)``
and are shifted to ``[0, n)``. Any other space (Dict, Tuple, MultiDiscrete, continuous actions,
...) is refused with a :class:`~lfd_torch.data.DataError`. Rewards and infos are not kept.

:func:`to_minari` writes :class:`Transitions` as a new local Minari dataset, one episode per
trajectory id (in increasing id order, each ordered by step), and returns the created
``minari.MinariDataset``. Minari stores one observation sequence per episode, so the episode's
observations are rebuilt as ``states`` followed by the last transition's ``next_state``; that is
the convention every lfd_torch sampler follows (``next_states[t] == states[t + 1]`` inside a
trajectory). For index states a break of that chain is a DataError (it would be lost); for float
observations it is not checked, and the ``next_state`` of every transition but the last of its
trajectory is dropped. The steps of each trajectory must be exactly ``0 .. T-1``. Minari marks
the end of an episode with its last termination or truncation flag; a trajectory whose last
transition has neither flag (e.g. one cut by hand) is written with its last step
``truncated=True``, which is what ``minari.DataCollector`` does too, so such a trajectory loads
back with that one flag set. Rewards are zero unless ``rewards`` is given. Round trip:
``load_minari(id)`` after ``to_minari(data, id, env=...)`` gives back ``data``'s arrays exactly
(trajectory ids renumbered ``0, 1, ...`` and rows ordered by trajectory then step) for data in
that order, when the env's spaces match the data's dtypes (e.g. float32 observations for a
float32 Box).

Pickles are never loaded: Minari keeps its arrays in HDF5 (or Arrow) files and its metadata in
JSON. The image JPEG compression of Minari is turned off when writing, so images stay exact.
"""

from __future__ import annotations

import inspect
import os
import re
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium
import numpy as np
import torch
from gymnasium.envs.registration import EnvSpec

from lfd_torch.data import DataError, Transitions

if TYPE_CHECKING:
    from types import ModuleType

    from minari import MinariDataset

__all__ = ["MINARI_EXTRA_MESSAGE", "load_minari", "local_minari_root", "to_minari"]

MINARI_EXTRA_MESSAGE = 'Minari datasets need the minari extra: pip install "lfd_torch[minari]"'
"""The message of the ImportError raised when ``minari`` is not installed."""

# Minari's id grammar, (namespace/)name-vN, with the version required (Minari needs it).
_DATASET_ID_RE = re.compile(r"^(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?-v\d+$")

# Minari warns when optional metadata is left out; to_minari documents them as optional.
_QUIET_MINARI_WARNINGS = (
    r"`(code_permalink|author|author_email)` is set to None",
    r"`eval_env` is set to None",
    r"env_spec is None",
)


def _import_minari() -> ModuleType:
    try:
        import minari
    except ImportError as err:
        raise ImportError(f"{MINARI_EXTRA_MESSAGE} (importing minari failed: {err})") from err
    return minari


def local_minari_root() -> Path:
    """The local Minari dataset root: ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``.

    The same rule as Minari's own, computed without creating the directory (Minari's helper
    creates it as a side effect).
    """
    root = os.environ.get("MINARI_DATASETS_PATH")
    if root is None:
        return Path(os.path.expanduser("~"), ".minari", "datasets")
    return Path(root)


def _is_dataset_id(text: str) -> bool:
    return _DATASET_ID_RE.fullmatch(text) is not None


def _data_dir(directory: Path) -> Path | None:
    """The ``data`` folder (holding ``metadata.json``) of a dataset directory, or None."""
    for candidate in (directory / "data", directory):
        if (candidate / "metadata.json").is_file():
            return candidate
    return None


def _resolve(name_or_path: str | os.PathLike[str]) -> tuple[Path, str]:
    """The data folder to open and a label for messages; DataError when there is none."""
    if isinstance(name_or_path, str) and _is_dataset_id(name_or_path):
        root = local_minari_root()
        found = _data_dir(root / name_or_path)
        if found is not None:
            return found, f"Minari dataset {name_or_path!r}"
    path = Path(name_or_path)
    if path.is_dir():
        found = _data_dir(path)
        if found is None:
            raise DataError(
                f"{str(path)!r} is not a Minari dataset directory (no data/metadata.json in it); "
                "pass the directory Minari created for the dataset (the one holding data/), or "
                "its id"
            )
        return found, f"Minari dataset at {str(path)!r}"
    if isinstance(name_or_path, str) and _is_dataset_id(name_or_path):
        root = local_minari_root()
        raise DataError(
            f"Minari dataset {name_or_path!r} was not found locally (looked in {str(root)!r}, "
            "the local Minari root: $MINARI_DATASETS_PATH, else ~/.minari/datasets); lfd_torch "
            f"never downloads datasets: run `minari download {name_or_path}` on a machine with "
            "network and copy it under that root (or set MINARI_DATASETS_PATH), or pass the "
            "path of a local dataset directory"
        )
    raise DataError(
        f"no Minari dataset {str(name_or_path)!r}: it is neither a directory nor a dataset id "
        "of the form (namespace/)name-vN; pass a local dataset directory or a dataset id"
    )


# --------------------------------------------------------------------------- spaces
def _obs_decoder(space: gymnasium.Space[Any]) -> Callable[[Any], np.ndarray]:
    """Minari observations ``[T+1, ...]`` to lfd_torch states ``[T+1]`` or ``[T+1, obs_dim]``."""
    if isinstance(space, gymnasium.spaces.Discrete):
        start = int(space.start)
        return lambda obs: np.asarray(obs).astype(np.int64).reshape(-1) - start
    if isinstance(space, gymnasium.spaces.Box):
        dtype = np.float32 if space.dtype == np.float32 else np.float64
        return lambda obs: np.asarray(obs).astype(dtype).reshape(len(obs), -1)
    raise DataError(
        f"the dataset's observation space is {space}; lfd_torch loads Box observations (as "
        "flat float vectors) or Discrete ones (as indices); convert the observations to one of "
        "those (e.g. gymnasium.spaces.flatten for Dict or Tuple) and write a new dataset"
    )


def _action_start(space: gymnasium.Space[Any]) -> int:
    if not isinstance(space, gymnasium.spaces.Discrete):
        raise DataError(
            f"the dataset's action space is {space}; lfd_torch learns from Discrete actions "
            "only; discretise the actions (and the dataset) first"
        )
    return int(space.start)


# --------------------------------------------------------------------------- loading
def load_minari(name_or_path: str | os.PathLike[str]) -> Transitions:
    """Read a local Minari dataset as :class:`Transitions` (see the module docstring).

    ``name_or_path`` is a dataset id (``"cartpole/expert-v0"``), looked up under
    :func:`local_minari_root`, or the path of a dataset directory (the one that holds ``data/``,
    or ``data/`` itself). A string is first tried as an id, then as a path. Nothing is ever
    downloaded. Trajectory ids are the episode indices ``0, 1, ...`` (an episode with no step
    has no transition and leaves its id unused).

    Raises:
        ImportError: ``minari`` is not installed (the message names the extra to install).
        DataError: no such local dataset, an unsupported observation or action space, or a
            malformed or unreadable dataset.
    """
    minari = _import_minari()
    data_path, label = _resolve(name_or_path)
    try:
        dataset = minari.MinariDataset(data_path)
    except ImportError:
        raise  # a missing storage back end (h5py, pyarrow): Minari's message says what to do
    except Exception as err:
        raise DataError(
            f"cannot open {label} ({type(err).__name__}: {err}); re-create or re-download it"
        ) from err
    obs_space, act_space = dataset.observation_space, dataset.action_space
    decode = _obs_decoder(obs_space)
    act_start = _action_start(act_space)

    cols: dict[str, list[np.ndarray]] = {
        name: []
        for name in (
            "states",
            "actions",
            "next_states",
            "trajectory_ids",
            "steps",
            "terminated",
            "truncated",
        )
    }
    try:
        for index, episode in enumerate(dataset.iterate_episodes()):
            n = len(episode.rewards)
            obs = decode(episode.observations)
            actions = np.asarray(episode.actions).astype(np.int64).reshape(-1) - act_start
            flags = [
                np.asarray(f).astype(bool).reshape(-1)
                for f in (episode.terminations, episode.truncations)
            ]
            lengths = (len(obs), len(actions), len(flags[0]), len(flags[1]))
            if lengths != (n + 1, n, n, n):
                raise DataError(
                    f"episode {index} of {label} has {n} rewards but observations, actions, "
                    f"terminations, truncations of lengths {lengths}; a Minari episode of T "
                    "steps needs T+1 observations and T of the rest: re-create the dataset"
                )
            if n == 0:
                continue
            cols["states"].append(obs[:-1])
            cols["next_states"].append(obs[1:])
            cols["actions"].append(actions)
            cols["trajectory_ids"].append(np.full(n, index, dtype=np.int64))
            cols["steps"].append(np.arange(n, dtype=np.int64))
            cols["terminated"].append(flags[0])
            cols["truncated"].append(flags[1])
    except DataError:
        raise
    except Exception as err:  # h5py / arrow / decoding errors: the files are damaged
        raise DataError(
            f"cannot read the episodes of {label} ({type(err).__name__}: {err}); the files are "
            "damaged or were not written by Minari, re-create or re-download the dataset"
        ) from err
    if not cols["actions"]:
        raise DataError(f"{label} has no transitions (no episode with a step); nothing to load")
    arrays = {name: np.concatenate(parts) for name, parts in cols.items()}
    n_states = int(obs_space.n) if isinstance(obs_space, gymnasium.spaces.Discrete) else None
    try:
        return Transitions.from_numpy(**arrays).validate(
            n_states=n_states, n_actions=int(act_space.n)
        )
    except DataError as err:
        raise DataError(f"{label}: {err}") from err


# --------------------------------------------------------------------------- writing
def _numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


def _infer_spaces(
    data: Transitions,
    observation_space: gymnasium.Space[Any] | None,
    action_space: gymnasium.Space[Any] | None,
) -> tuple[gymnasium.Space[Any], gymnasium.Space[Any]]:
    if observation_space is None:
        if data.is_tabular:
            high = int(torch.maximum(data.states.max(), data.next_states.max()))
            observation_space = gymnasium.spaces.Discrete(high + 1)
        else:
            dtype = np.float32 if data.states.dtype == torch.float32 else np.float64
            observation_space = gymnasium.spaces.Box(
                -np.inf, np.inf, (int(data.states.shape[1]),), dtype
            )
    if action_space is None:
        action_space = gymnasium.spaces.Discrete(int(data.actions.max()) + 1)
    return observation_space, action_space


def _check_spaces(
    data: Transitions, obs_space: gymnasium.Space[Any], act_space: gymnasium.Space[Any]
) -> None:
    if not isinstance(act_space, gymnasium.spaces.Discrete):
        raise DataError(
            f"the action space is {act_space}; lfd_torch's actions are indices of a Discrete "
            "space: pass an env or action_space with a Discrete action space"
        )
    if int(data.actions.max()) >= int(act_space.n):
        raise DataError(
            f"actions go up to {int(data.actions.max())} but the action space is {act_space}; "
            "pass the env the data was collected in"
        )
    if data.is_tabular:
        if not isinstance(obs_space, gymnasium.spaces.Discrete):
            raise DataError(
                f"the states are indices but the observation space is {obs_space}; pass an env "
                "or observation_space with a Discrete observation space"
            )
        high = int(torch.maximum(data.states.max(), data.next_states.max()))
        if high >= int(obs_space.n):
            raise DataError(
                f"state indices go up to {high} but the observation space is {obs_space}; pass "
                "the env the data was collected in"
            )
    else:
        if not isinstance(obs_space, gymnasium.spaces.Box):
            raise DataError(
                f"the states are float observations but the observation space is {obs_space}; "
                "pass an env or observation_space with a Box observation space"
            )
        size = int(np.prod(obs_space.shape))
        if size != int(data.states.shape[1]):
            raise DataError(
                f"the observations have {int(data.states.shape[1])} entries but the observation "
                f"space {obs_space} holds {size}; pass the env the data was collected in"
            )


def _encode_obs(obs: np.ndarray, space: gymnasium.Space[Any], tid: int) -> np.ndarray:
    """lfd_torch states ``[T+1]`` / ``[T+1, d]`` to Minari observations in ``space``."""
    if isinstance(space, gymnasium.spaces.Discrete):
        return (obs + int(space.start)).astype(space.dtype)
    assert isinstance(space, gymnasium.spaces.Box)
    out = obs.reshape(len(obs), *space.shape).astype(space.dtype)
    if np.issubdtype(space.dtype, np.integer) and not np.array_equal(
        out.reshape(len(obs), -1), obs
    ):
        raise DataError(
            f"trajectory {tid}: the observation space {space} holds integers but the "
            "observations are not integers in its range; pass the env the data came from"
        )
    return out


def _episode_buffers(
    data: Transitions,
    obs_space: gymnasium.Space[Any],
    act_space: gymnasium.spaces.Discrete,
    rewards: np.ndarray,
) -> list[Any]:
    from minari.data_collector.episode_buffer import EpisodeBuffer

    ids, steps = _numpy(data.trajectory_ids), _numpy(data.steps)
    order = np.lexsort((steps, ids))  # by trajectory id, then step
    ids, steps = ids[order], steps[order]
    states = _numpy(data.states)[order]
    next_states = _numpy(data.next_states)[order]
    actions = _numpy(data.actions)[order]
    terminated = _numpy(data.terminated)[order]
    truncated = _numpy(data.truncated)[order]
    rewards = rewards[order]

    bounds = np.flatnonzero(np.diff(ids)) + 1
    buffers = []
    for rows in np.split(np.arange(len(ids)), bounds):
        tid, n = int(ids[rows[0]]), len(rows)
        if not np.array_equal(steps[rows], np.arange(n)):
            shown = steps[rows][:10].tolist()
            raise DataError(
                f"trajectory {tid} has steps {shown}{' ...' if n > 10 else ''}, not 0..{n - 1}; "
                "a Minari episode needs every step of its trajectory from 0: drop the "
                "incomplete trajectory or renumber its steps"
            )
        s, ns = states[rows], next_states[rows]
        if data.is_tabular and not np.array_equal(ns[:-1], s[1:]):
            t = int(np.flatnonzero(ns[:-1] != s[1:])[0])
            raise DataError(
                f"trajectory {tid}: next_states[{t}] = {int(ns[t])} but the state at step "
                f"{t + 1} is {int(s[t + 1])}; a Minari episode is one chain of observations, "
                "so split the trajectory where it breaks"
            )
        obs = _encode_obs(np.concatenate([s, ns[-1:]]), obs_space, tid)
        term, trunc = terminated[rows].copy(), truncated[rows].copy()
        if not (term[-1] or trunc[-1]):
            trunc[-1] = True  # Minari's episodes end with a flag (DataCollector does the same)
        buffers.append(
            EpisodeBuffer(
                observations=obs,
                actions=(actions[rows] + int(act_space.start)).astype(act_space.dtype),
                rewards=rewards[rows],
                terminations=term,
                truncations=trunc,
            )
        )
    return buffers


def to_minari(
    data: Transitions,
    dataset_id: str,
    *,
    env: gymnasium.Env[Any, Any] | str | EnvSpec | None,
    observation_space: gymnasium.Space[Any] | None = None,
    action_space: gymnasium.Space[Any] | None = None,
    rewards: np.ndarray | torch.Tensor | None = None,
    eval_env: gymnasium.Env[Any, Any] | str | EnvSpec | None = None,
    algorithm_name: str = "unknown",
    author: str | set[str] | None = None,
    author_email: str | set[str] | None = None,
    code_permalink: str | None = None,
    description: str | None = None,
    requirements: list[str] | None = None,
    data_format: str = "hdf5",
) -> MinariDataset:
    """Write ``data`` as the new local Minari dataset ``dataset_id`` and return it.

    The dataset goes under :func:`local_minari_root` (``$MINARI_DATASETS_PATH``, else
    ``~/.minari/datasets``), one episode per trajectory; the conventions (observation chains,
    a last step without flags written as truncated, contiguous steps) are in the module
    docstring. Nothing is written when ``data`` is refused, and a failed write removes the
    partial dataset.

    Args:
        data: the transitions.
        dataset_id: ``(namespace/)name-vN``, e.g. ``"garnet/expert-v0"``; it must not exist yet.
        env: the env the data came from (an env, its id or its spec): Minari stores its spec,
            and its spaces give the stored observation and action spaces. ``None``: no env is
            recorded and the spaces are ``observation_space`` / ``action_space``, or, when those
            are not given, inferred from the data (``Discrete(max + 1)`` for indices and
            actions, an unbounded ``Box`` for float observations).
        observation_space, action_space: override the env's spaces.
        rewards: float ``[N]``, one per row of ``data`` (default all zero).
        eval_env: the env to evaluate on (default: ``env``).
        algorithm_name, author, author_email, code_permalink, description, requirements:
            Minari's dataset metadata (``description`` defaults to a summary of ``data``).
        data_format: Minari's storage, ``"hdf5"`` (default) or ``"arrow"`` (needs pyarrow).

    Raises:
        ImportError: ``minari`` is not installed.
        DataError: a malformed id or an existing dataset, data that does not fit the spaces,
            a trajectory whose steps are not 0..T-1 or whose index states do not chain, or
            rewards of the wrong shape.
    """
    minari = _import_minari()
    data.validate()
    if not _is_dataset_id(dataset_id):
        raise DataError(
            f"{dataset_id!r} is not a Minari dataset id; use (namespace/)name-vN, e.g. "
            "'garnet/expert-v0' (Minari requires the version suffix)"
        )
    target = local_minari_root() / dataset_id
    if target.exists():
        raise DataError(
            f"a Minari dataset {dataset_id!r} already exists at {str(target)!r}; choose another "
            f"id or version, or delete it with minari.delete_dataset({dataset_id!r})"
        )

    made_env: gymnasium.Env[Any, Any] | None = None
    if isinstance(env, str | EnvSpec):
        made_env = gymnasium.make(env)
        env_arg: gymnasium.Env[Any, Any] | None = made_env
    elif env is None or isinstance(env, gymnasium.Env):
        env_arg = env
    else:
        raise TypeError(
            f"env must be a gymnasium.Env, an env id, an EnvSpec or None, got {type(env)}"
        )
    try:
        if env_arg is not None:
            if observation_space is None:
                observation_space = env_arg.observation_space
            if action_space is None:
                action_space = env_arg.action_space
        obs_space, act_space = _infer_spaces(data, observation_space, action_space)
        _check_spaces(data, obs_space, act_space)
        assert isinstance(act_space, gymnasium.spaces.Discrete)

        if rewards is None:
            reward_array = np.zeros(len(data), dtype=np.float64)
        else:
            if isinstance(rewards, torch.Tensor):
                rewards = rewards.detach().cpu().numpy()
            reward_array = np.asarray(rewards, dtype=np.float64)
            if reward_array.shape != (len(data),):
                raise DataError(
                    f"rewards must be one float per transition, shape ({len(data)},), got "
                    f"{reward_array.shape}"
                )
        buffers = _episode_buffers(data, obs_space, act_space, reward_array)

        if description is None:
            description = (
                f"{len(data)} transitions in {len(buffers)} trajectories, written by "
                "lfd_torch.minari_io.to_minari"
            )
        # Minari records an eval env by its spec: an env built without gymnasium.make has none
        default_eval = env_arg if env_arg is not None and env_arg.spec is not None else None
        extra: dict[str, Any] = {}
        if "jpeg_encoding" in inspect.signature(minari.create_dataset_from_buffers).parameters:
            extra["jpeg_encoding"] = False  # lossless: the data must come back as it was
        try:
            with warnings.catch_warnings():
                for message in _QUIET_MINARI_WARNINGS:
                    warnings.filterwarnings("ignore", message=message, category=UserWarning)
                return minari.create_dataset_from_buffers(
                    dataset_id,
                    buffers,
                    env=env_arg,
                    eval_env=eval_env if eval_env is not None else default_eval,
                    algorithm_name=algorithm_name,
                    author=author,
                    author_email=author_email,
                    code_permalink=code_permalink,
                    action_space=act_space,
                    observation_space=obs_space,
                    description=description,
                    data_format=data_format,
                    requirements=requirements,
                    **extra,
                )
        except BaseException:
            if target.exists():  # it did not exist before: remove the partial dataset
                shutil.rmtree(target, ignore_errors=True)
            raise
    finally:
        if made_env is not None:
            made_env.close()
