"""Transitions ``(s, a, s', trajectory id, step, terminated, truncated)``: sampling, validation,
files (SPEC section 2; episodic tasks: SPEC section 10).

D_E holds L_E trajectories of H_E transitions of pi_E, D_NE holds L_NE trajectories of H_NE
transitions of the uniform policy, and D_R = D_E ∪ D_NE (``d_e + d_ne``). Every transition keeps
its trajectory id and step index, because LSTD-mu needs the next action of the same trajectory and
mu_E(rho) needs the start states.

A transition whose ``terminated`` flag is set has no successor value: every sampled Bellman
quantity uses ``Q(s, a) - gamma (1 - terminated) max_b Q(s', b)``. ``truncated`` (a time limit)
is recorded but is not terminal. Garnet data never terminates.

States are either integer indices (a :class:`~lfd_torch.mdp.TabularMDP` or a ``Discrete``
observation space) or float observation vectors ``[N, obs_dim]`` (any other Gymnasium env).

Files are ``.npz`` archives with the arrays of :meth:`Transitions.as_numpy`; ``terminated``
and ``truncated`` are optional on reading (a file without them loads as never-terminating). They
are read with ``allow_pickle=False``: a data file can never run code, and one that holds pickled
(object) arrays is refused with a :class:`DataError`.
"""

from __future__ import annotations

import dataclasses
import operator
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium
import numpy as np
import torch
from torch import Tensor

from lfd_torch.atomic import atomic_open
from lfd_torch.mdp import TabularMDP
from lfd_torch.npz import DEFAULT_MAX_BYTES, NpzError, read_npz

__all__ = [
    "Batch",
    "FIELDS",
    "FLAG_FIELDS",
    "ALL_FIELDS",
    "DataError",
    "NextActions",
    "Transitions",
    "sample_env",
    "sample_mdp",
    "uniform_policy",
]

FIELDS: tuple[str, ...] = ("states", "actions", "next_states", "trajectory_ids", "steps")
"""The arrays every data set has, in file order."""

FLAG_FIELDS: tuple[str, ...] = ("terminated", "truncated")
"""Optional bool arrays: all False when a file or a constructor call leaves them out."""

ALL_FIELDS: tuple[str, ...] = FIELDS + FLAG_FIELDS

_INDEX_FIELDS = ("actions", "trajectory_ids", "steps")


class DataError(ValueError):
    """A data set or data file is malformed; the message says what is wrong and how to fix it."""


class NextActions(NamedTuple):
    """``actions[i]``: the action of the transition that follows i in its trajectory (0 where
    there is none, so it is always a safe index); ``valid[i]``: whether there is one."""

    actions: Tensor
    valid: Tensor


# --------------------------------------------------------------------------- Transitions


def positions_in_runs(starts: Tensor) -> Tensor:
    """The position of each element inside its run, int64 ``[N]``, for a bool mask ``starts``
    ``[N]`` that is True where a run begins (``starts[0]`` must be True): 0 at a start, then 1,
    2, ... up to the next start."""
    rows = torch.arange(starts.shape[0], device=starts.device)
    first = torch.cummax(torch.where(starts, rows, torch.zeros_like(rows)), 0).values
    return rows - first


@dataclass(frozen=True, eq=False)  # eq=False: dataclass == on tensors would raise, not compare
class Transitions:
    """A set of transitions, one row per transition, stored as torch tensors.

    Fields:
        states: int64 ``[N]`` state indices, or float ``[N, obs_dim]`` observations.
        actions: int64 ``[N]`` action indices.
        next_states: same dtype and shape as ``states``.
        trajectory_ids: int64 ``[N]``; transitions of one trajectory share an id.
        steps: int64 ``[N]`` the step index t >= 0 of the transition inside its trajectory.
        terminated: bool ``[N]``: ``s'`` is terminal (no successor value). Default all False.
        truncated: bool ``[N]``: the episode was cut after this transition by a time limit (not
            terminal: ``s'`` keeps its value). Default all False.

    The constructor does not validate (it is also the cheap internal path); :meth:`from_numpy`,
    :meth:`load` and :meth:`concat` do, and :meth:`validate` can be called at any time.
    """

    states: Tensor
    actions: Tensor
    next_states: Tensor
    trajectory_ids: Tensor
    steps: Tensor
    # None by default, replaced by all-False flags in __post_init__: a Tensor once built
    terminated: Tensor = None  # type: ignore[assignment]
    truncated: Tensor = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        # frozen: the defaults are set once, here (never-terminating data, e.g. a Garnet's)
        for name in FLAG_FIELDS:
            if getattr(self, name) is None and isinstance(self.actions, Tensor):
                flags = torch.zeros(self.actions.shape[:1], dtype=torch.bool, device=self.device)
                object.__setattr__(self, name, flags)

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def __repr__(self) -> str:
        kind = "indices" if self.is_tabular else f"obs_dim={self.states.shape[-1]}"
        return (
            f"Transitions(n={len(self)}, trajectories={self.n_trajectories}, states {kind}, "
            f"device={self.states.device})"
        )

    @property
    def is_tabular(self) -> bool:
        """True when states are integer indices, False when they are float observations."""
        return not self.states.is_floating_point()

    @property
    def n_trajectories(self) -> int:
        return int(torch.unique(self.trajectory_ids).numel())

    @property
    def device(self) -> torch.device:
        return self.states.device

    def to(self, device: torch.device | str) -> Transitions:
        return Transitions(**{name: getattr(self, name).to(device) for name in ALL_FIELDS})

    def select(self, index: Tensor) -> Transitions:
        """The transitions at ``index`` (int64 positions or a bool mask), e.g. a minibatch.
        Rows keep their trajectory ids and steps; not validated (the cheap internal path)."""
        return Transitions(**{name: getattr(self, name)[index] for name in ALL_FIELDS})

    def subsample(self, every: int) -> Transitions:
        """Every ``every``-th step of each trajectory, from its first: ordered by ``steps``
        within a trajectory (row order among equal steps), the rows at positions 0, ``every``,
        2 ``every``, ... IQ-Learn's offline protocol keeps every 20th of one episode. Rows keep
        their order in the data, and each keeps its own successor and flags, so its sampled
        Bellman quantities are those of the full data."""
        given = every
        try:
            every = -1 if isinstance(given, bool) else operator.index(given)
        except TypeError:
            every = -1
        if every < 1:
            raise ValueError(f"every={given!r}: must be an integer >= 1 (1 keeps every row)")
        n = self.trajectory_ids.shape[0]
        if every == 1 or n == 0:
            return self
        traj, steps = self.trajectory_ids, self.steps
        # rows by (trajectory, step); steps are >= 0 (validate), so the key orders both
        key = (traj - traj.min()) * (int(steps.max()) + 1) + steps
        order = torch.argsort(key, stable=True)
        grouped = traj[order]
        starts = torch.ones(n, dtype=torch.bool, device=traj.device)
        starts[1:] = grouped[1:] != grouped[:-1]
        position = torch.empty_like(traj)
        position[order] = positions_in_runs(starts)
        return self.select(position % every == 0)

    @property
    def has_terminals(self) -> bool:
        """Whether any transition is terminal (then Bellman quantities mask its successor)."""
        return bool(self.terminated.any())

    # -------------------------------------------------------------- validation
    def validate(self, n_states: int | None = None, n_actions: int | None = None) -> Transitions:
        """Check shapes, dtypes and ranges; raise :class:`DataError` saying how to fix a problem.

        ``n_states`` / ``n_actions`` add the range checks ``0 <= s < n_states`` (integer states
        only) and ``0 <= a < n_actions``. Returns ``self`` so that it chains.
        """
        arrays = {name: getattr(self, name) for name in ALL_FIELDS}
        for name, t in arrays.items():
            if not isinstance(t, Tensor):
                raise DataError(
                    f"{name} is a {type(t).__name__}, not a torch.Tensor; build the data set with "
                    "Transitions.from_numpy(...), which converts arrays"
                )
        _check_dims(arrays)
        lengths = {name: int(t.shape[0]) for name, t in arrays.items()}
        if len(set(lengths.values())) > 1:
            listed = ", ".join(f"{k}={v}" for k, v in lengths.items())
            raise DataError(
                f"arrays have different lengths ({listed}); every array needs exactly one entry "
                "per transition, so rebuild them from the same rollouts"
            )
        if lengths["actions"] == 0:
            raise DataError(
                "the data set is empty (0 transitions); sample at least one trajectory with "
                "horizon >= 1"
            )
        _check_dtypes(arrays)
        s, a = self.states, self.actions
        if self.is_tabular:
            low = int(torch.minimum(s.min(), self.next_states.min()))
            high = int(torch.maximum(s.max(), self.next_states.max()))
            if low < 0 or (n_states is not None and high >= n_states):
                bound = f"[0, {n_states})" if n_states is not None else "[0, n_states)"
                raise DataError(
                    f"states / next_states must be indices in {bound}, found values in "
                    f"[{low}, {high}]; check that the data was collected on this MDP"
                )
        else:
            if n_states is not None:
                raise DataError(
                    f"n_states={n_states} was given but the states are float observations "
                    f"[N, {s.shape[1]}]; pass n_states only for index states"
                )
            for name in ("states", "next_states"):
                if not bool(torch.isfinite(arrays[name]).all()):
                    raise DataError(
                        f"{name} contains NaN or inf; drop or repair those transitions (an env "
                        "that returns non-finite observations is usually diverging)"
                    )
        a_low, a_high = int(a.min()), int(a.max())
        if a_low < 0 or (n_actions is not None and a_high >= n_actions):
            bound = f"[0, {n_actions})" if n_actions is not None else "[0, n_actions)"
            raise DataError(
                f"actions must be indices in {bound}, found values in [{a_low}, {a_high}]; "
                "check that the data was collected with this action space"
            )
        if int(self.steps.min()) < 0:
            raise DataError(
                f"steps must be >= 0 (the index t of a transition in its trajectory), found "
                f"{int(self.steps.min())}; number the steps of each trajectory from 0"
            )
        pairs = torch.stack([self.trajectory_ids, self.steps], dim=1)
        if torch.unique(pairs, dim=0).shape[0] != len(self):
            raise DataError(
                "some (trajectory_id, step) pair occurs twice; give distinct trajectories "
                "distinct ids (Transitions.concat / + renumbers them for you)"
            )
        return self

    # --------------------------------------------------------- numpy and files
    @classmethod
    def from_numpy(
        cls,
        *,
        states: Any,
        actions: Any,
        next_states: Any,
        trajectory_ids: Any,
        steps: Any,
        terminated: Any = None,
        truncated: Any = None,
    ) -> Transitions:
        """Build and validate from array-likes; integer arrays become int64.

        Called as ``Transitions.from_numpy(**arrays)`` with the keys of :meth:`as_numpy`;
        ``terminated`` / ``truncated`` (bool) may be left out: no transition is terminal.
        """
        given = dict(
            states=states,
            actions=actions,
            next_states=next_states,
            trajectory_ids=trajectory_ids,
            steps=steps,
            terminated=terminated,
            truncated=truncated,
        )
        return cls(
            **{name: _to_tensor(name, x) for name, x in given.items() if x is not None}
        ).validate()

    def as_numpy(self) -> dict[str, np.ndarray]:
        """The seven arrays, on the CPU, under the keys of :data:`ALL_FIELDS`."""
        return {name: getattr(self, name).detach().cpu().numpy() for name in ALL_FIELDS}

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write an ``.npz`` file atomically: a crash never leaves a half-written data set.

        The archive is written to a temporary file in the same directory, then moved over
        ``path`` with ``os.replace`` (atomic on one file system). ``path`` is used as given.
        """
        self.validate()
        with atomic_open(path) as f:
            # ** of a dict also matches allow_pickle: bool for mypy, not at run time
            np.savez_compressed(f, **self.as_numpy())  # type: ignore[arg-type]

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], *, max_bytes: int = DEFAULT_MAX_BYTES
    ) -> Transitions:
        """Read a file written by :meth:`save` (``allow_pickle=False``) and validate it.

        Every problem with the file is a :class:`DataError`; extra arrays are ignored. A file
        without ``terminated`` / ``truncated`` (written before they existed, or by another tool)
        loads as never-terminating. The archive is read member by member
        (:func:`lfd_torch.npz.read_npz`): declared sizes above ``max_bytes`` in total, duplicate
        member names and object arrays are refused before anything is inflated.
        """
        path = Path(path)
        try:
            arrays = read_npz(path, names=ALL_FIELDS, max_bytes=max_bytes)
        except NpzError as err:
            raise DataError(str(err)) from None
        missing = [name for name in FIELDS if name not in arrays]
        if missing:
            raise DataError(
                f"{str(path)!r} lacks the arrays {missing}; a data file needs "
                f"{list(FIELDS)} (and optionally {list(FLAG_FIELDS)}; found {sorted(arrays)})"
            )
        try:
            return cls.from_numpy(**arrays)
        except DataError as err:
            raise DataError(f"{str(path)!r}: {err}") from err

    # ------------------------------------------------------------- combining
    def concat(self, *others: Transitions | Iterable[Transitions]) -> Transitions:
        """``self`` followed by ``others`` (D_R = D_E ∪ D_NE), with trajectory ids kept distinct.

        Each later set's ids are shifted to start just above the ids so far, so ``d_e + d_ne``
        keeps D_E's ids and renumbers D_NE's after them. ``others`` may be sets or iterables of
        sets; they are moved to ``self``'s device.
        """
        parts = [self]
        for other in others:
            parts.extend([other] if isinstance(other, Transitions) else other)
        kinds = {(p.states.dtype, tuple(p.states.shape[1:])) for p in parts}
        if len(kinds) > 1:
            raise DataError(
                f"cannot concatenate data sets whose states differ in dtype or shape {kinds}; "
                "collect them from the same environment"
            )
        shifted = [self]
        next_id = int(self.trajectory_ids.max()) + 1
        for p in parts[1:]:
            p = p.to(self.device)
            ids = p.trajectory_ids - p.trajectory_ids.min() + next_id
            next_id = int(ids.max()) + 1
            shifted.append(dataclasses.replace(p, trajectory_ids=ids))
        return Transitions(
            **{name: torch.cat([getattr(p, name) for p in shifted]) for name in ALL_FIELDS}
        ).validate()

    def __add__(self, other: object) -> Transitions:
        if not isinstance(other, Transitions):
            return NotImplemented
        return self.concat(other)

    def to_minari(self, dataset_id: str, **kwargs: Any) -> Any:
        """Write a local Minari dataset (needs the ``minari`` extra); see
        :func:`lfd_torch.minari_io.to_minari` for the options."""
        from lfd_torch.minari_io import to_minari

        return to_minari(self, dataset_id, **kwargs)

    # ----------------------------------------------------------- trajectories
    def trajectory_starts(self) -> Tensor:
        """Bool ``[N]``: the first transition of each trajectory (its smallest step; step 0 for
        data sampled here). Used for mu_E(rho), the mean over start states (SPEC section 7)."""
        _, inverse = torch.unique(self.trajectory_ids, return_inverse=True)
        first = torch.full(
            (int(inverse.max()) + 1,), torch.iinfo(torch.int64).max, device=self.device
        )
        first = first.scatter_reduce(0, inverse, self.steps, reduce="amin")
        return self.steps == first[inverse]

    def next_actions(self) -> NextActions:
        """For each transition, the action taken at the next step of the same trajectory.

        LSTD-mu needs a' at s' (SPEC section 7); the last transition of a trajectory has none and
        is marked invalid. "Next" means same trajectory id and step + 1, so a gap left by dropped
        transitions also marks the transition invalid rather than pairing it with a wrong a'.
        """
        n = len(self)
        order = torch.sort(self.steps, stable=True).indices
        order = order[torch.sort(self.trajectory_ids[order], stable=True).indices]
        ids, steps, acts = self.trajectory_ids[order], self.steps[order], self.actions[order]
        follows = (ids[1:] == ids[:-1]) & (steps[1:] == steps[:-1] + 1)
        valid_sorted = torch.cat([follows, follows.new_zeros(1)])
        next_sorted = torch.cat([acts[1:], acts.new_zeros(1)]) * valid_sorted
        valid = torch.empty(n, dtype=torch.bool, device=self.device)
        nxt = torch.empty(n, dtype=torch.int64, device=self.device)
        valid[order], nxt[order] = valid_sorted, next_sorted
        return NextActions(nxt, valid)


def _check_dims(arrays: dict[str, Tensor]) -> None:
    for name in (*_INDEX_FIELDS, *FLAG_FIELDS):
        if arrays[name].dim() != 1:
            raise DataError(
                f"{name} must be 1-D [N], got shape {tuple(arrays[name].shape)}; "
                "flatten it with .reshape(-1)"
            )
    s, ns = arrays["states"], arrays["next_states"]
    for name, t in (("states", s), ("next_states", ns)):
        if t.dim() not in (1, 2):
            raise DataError(
                f"{name} must be [N] indices or [N, obs_dim] observations, got shape "
                f"{tuple(t.shape)}; flatten each observation to a vector"
            )
    if s.shape[1:] != ns.shape[1:]:
        raise DataError(
            f"states {tuple(s.shape)} and next_states {tuple(ns.shape)} have different shapes; "
            "both must be the same kind of state, from the same environment"
        )


def _check_dtypes(arrays: dict[str, Tensor]) -> None:
    for name in _INDEX_FIELDS:
        if arrays[name].dtype != torch.int64:
            raise DataError(
                f"{name} must be int64 indices, got {arrays[name].dtype}; convert with .long() "
                "(a float or bool array here usually means columns were mixed up)"
            )
    for name in FLAG_FIELDS:
        if arrays[name].dtype != torch.bool:
            raise DataError(
                f"{name} must be a bool flag per transition, got {arrays[name].dtype}; convert "
                "0/1 values with .astype(bool) (numpy) or .bool() (torch)"
            )
    s, ns = arrays["states"], arrays["next_states"]
    for name, t in (("states", s), ("next_states", ns)):
        if not (t.is_floating_point() or t.dtype == torch.int64):
            raise DataError(
                f"{name} must be int64 indices or float observations, got {t.dtype}; "
                "convert with .long() or .float()"
            )
    if s.dtype != ns.dtype:
        raise DataError(
            f"states are {s.dtype} but next_states are {ns.dtype}; both must be the same kind "
            "of state (indices or observations) with the same dtype"
        )
    if not s.is_floating_point() and s.dim() != 1:
        raise DataError(
            f"integer states must be 1-D indices [N], got shape {tuple(s.shape)}; store "
            "vector observations as floats"
        )
    if s.is_floating_point() and s.dim() != 2:
        raise DataError(
            f"float states must be observations [N, obs_dim], got shape {tuple(s.shape)}; "
            "use .reshape(-1, 1) for scalar observations, or int64 for state indices"
        )


def _to_tensor(name: str, x: Any) -> Tensor:
    """One array-like to a tensor, refusing what lfd_torch cannot store (objects, strings)."""
    if isinstance(x, Tensor):
        return x
    arr = np.asarray(x) if not isinstance(x, np.ndarray) else x
    kind = arr.dtype.kind
    if kind == "O":
        raise DataError(
            f"{name} is an object array; store plain numeric arrays (object arrays mean ragged "
            "or pickled data, which lfd_torch never loads)"
        )
    if name in FLAG_FIELDS and kind != "b":  # refused in the file's own dtype, not int64
        raise DataError(
            f"{name} must be a bool flag per transition, got {arr.dtype}; convert 0/1 values "
            "with .astype(bool) (numpy) or .bool() (torch)"
        )
    if kind in "iu":
        if kind == "u" and arr.size and int(arr.max()) > np.iinfo(np.int64).max:
            raise DataError(f"{name} holds values too large for int64; they cannot be indices")
        arr = arr.astype(np.int64)
    elif kind not in "fb":
        raise DataError(
            f"{name} has dtype {arr.dtype}, which is neither integer nor float; store indices as "
            "int64 and observations as float32 / float64"
        )
    return torch.from_numpy(np.array(arr, copy=True))


@dataclass(frozen=True)
class Batch:
    """What an algorithm learns from.

    ``expert`` is D_E (its (s, a) pairs are D_CE); ``transitions`` is D_R = D_E ∪ D_NE;
    ``gamma`` the discount the learner assumes; ``n_states`` is known for tabular problems.
    """

    expert: Transitions
    transitions: Transitions
    n_actions: int
    gamma: float
    n_states: int | None = None

    def to(self, device: torch.device | str) -> Batch:
        return Batch(
            self.expert.to(device),
            self.transitions.to(device),
            self.n_actions,
            self.gamma,
            self.n_states,
        )

    def sample(self, size: int, generator: torch.Generator) -> Batch:
        """A minibatch: ``size`` expert pairs and ``size`` transitions of D_R, each drawn
        uniformly with replacement (all of a set when it is no larger than ``size``)."""

        def draw(data: Transitions) -> Transitions:
            n = len(data)
            if n <= size:
                return data
            index = torch.randint(n, (size,), generator=generator)
            return data.select(index.to(data.device))

        return Batch(
            draw(self.expert), draw(self.transitions), self.n_actions, self.gamma, self.n_states
        )


# --------------------------------------------------------------------------- sampling
def uniform_policy(
    n_states: int, n_actions: int, *, device: torch.device | str | None = None
) -> Tensor:
    """The uniform random policy ``[S, A]`` (float64) that collects D_NE (SPEC section 2)."""
    return torch.full((n_states, n_actions), 1.0 / n_actions, dtype=torch.float64, device=device)


def _as_rng(rng: np.random.Generator | int) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, int | np.integer) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise TypeError(f"rng must be a numpy.random.Generator or an int seed, got {rng!r}")


def _inverse_cdf_table(probs: np.ndarray) -> np.ndarray:
    """Cumulative sums along the last axis, made safe for :func:`_pick`.

    From the last positive-probability slot on, the table is ``+inf``: a uniform ``u < 1`` then
    always lands on or before that slot, even when round-off makes the true sum a hair below
    ``u``. A zero-probability slot repeats the previous cumulative value, so ``count(cdf <= u)``
    skips it; together, a zero-probability (e.g. padding) slot can never be chosen.
    """
    cdf = np.cumsum(probs, axis=-1)
    positive = probs > 0
    width = probs.shape[-1]
    last = width - 1 - np.argmax(positive[..., ::-1], axis=-1)
    cdf[np.arange(width) >= last[..., None]] = np.inf
    return cdf


def _pick(cdf_rows: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse-CDF draw: for each row, the first slot whose cumulative value exceeds ``u``."""
    return np.minimum((cdf_rows <= u[:, None]).sum(axis=1), cdf_rows.shape[1] - 1)


def _policy_array(policy: Tensor | np.ndarray, n_states: int, n_actions: int) -> np.ndarray:
    if isinstance(policy, Tensor):
        policy = policy.detach().cpu().numpy()
    pi = np.asarray(policy, dtype=np.float64)
    if pi.shape != (n_states, n_actions):
        raise ValueError(
            f"policy must be an [S, A] = [{n_states}, {n_actions}] table of probabilities, got "
            f"shape {pi.shape}; one-hot encode a deterministic policy"
        )
    if not np.isfinite(pi).all() or (pi < 0).any():
        raise ValueError("policy probabilities must be finite and non-negative")
    worst = float(np.abs(pi.sum(axis=1) - 1.0).max())
    if worst > 1e-6:
        raise ValueError(
            f"each policy row must sum to 1; the worst row is off by {worst:.3g} (normalise it)"
        )
    return pi


def sample_mdp(
    mdp: TabularMDP,
    policy: Tensor | np.ndarray,
    *,
    n_trajectories: int,
    horizon: int,
    rng: np.random.Generator | int,
    start_states: Tensor | np.ndarray | int | None = None,
) -> Transitions:
    """Roll out ``policy`` in ``mdp``: ``n_trajectories`` trajectories of ``horizon`` transitions.

    ``policy`` is an ``[S, A]`` table of probabilities. Each trajectory starts from
    ``s_0 ~ rho`` = uniform over states (SPEC notation) unless ``start_states`` (one per
    trajectory, or one for all) is given. Trajectories run in parallel, vectorised with numpy.

    Order of random draws, fixed so that one seed always gives the same data:
    ``rng.integers(0, S, size=n_trajectories)`` for the start states (skipped when
    ``start_states`` is given), then for each step t = 0..H-1 one
    ``rng.random((n_trajectories, 2))``: column 0 picks the action by inverse CDF on
    ``policy[s]``, column 1 the successor slot by inverse CDF on ``probs[s, a, :]``.

    Rows are ordered by trajectory, then step; the result lives on ``mdp.device``.
    """
    if mdp.batch_shape:
        raise ValueError(
            f"sample_mdp needs an unbatched TabularMDP, got batch_shape "
            f"{tuple(mdp.batch_shape)}; sample each MDP of the batch with mdp[i]"
        )
    if n_trajectories < 1 or horizon < 1:
        raise ValueError(
            f"need n_trajectories >= 1 and horizon >= 1, got {n_trajectories} and {horizon}"
        )
    gen = _as_rng(rng)
    n_s, n_a = mdp.n_states, mdp.n_actions
    pi_cdf = _inverse_cdf_table(_policy_array(policy, n_s, n_a))
    succ_cdf = _inverse_cdf_table(mdp.probs.detach().cpu().numpy())
    succ = mdp.next_states.detach().cpu().numpy()

    if start_states is None:
        s = gen.integers(0, n_s, size=n_trajectories)
    else:
        if isinstance(start_states, Tensor):
            start_states = start_states.detach().cpu().numpy()
        s = np.broadcast_to(np.asarray(start_states, dtype=np.int64), (n_trajectories,)).copy()
        if s.min() < 0 or s.max() >= n_s:
            raise ValueError(f"start_states must lie in [0, {n_s}), got {s.min()}..{s.max()}")

    states = np.empty((horizon, n_trajectories), dtype=np.int64)
    actions = np.empty_like(states)
    next_states = np.empty_like(states)
    rows = np.arange(n_trajectories)
    for t in range(horizon):
        u = gen.random((n_trajectories, 2))
        a = _pick(pi_cdf[s], u[:, 0])
        slot = _pick(succ_cdf[s, a], u[:, 1])
        s_next = succ[s, a][rows, slot]
        states[t], actions[t], next_states[t] = s, a, s_next
        s = s_next

    def flat(x: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(x.T).reshape(-1)).to(mdp.device)

    return Transitions(
        states=flat(states),
        actions=flat(actions),
        next_states=flat(next_states),
        trajectory_ids=flat(np.broadcast_to(rows, (horizon, n_trajectories))),
        steps=flat(np.broadcast_to(np.arange(horizon)[:, None], (horizon, n_trajectories))),
        # no state of a TabularMDP is terminal; the horizon is a time limit
        truncated=flat(np.broadcast_to(np.arange(horizon)[:, None] == horizon - 1, states.shape)),
    ).validate(n_s, n_a)


def sample_env(
    env: gymnasium.Env,
    policy: Callable[[Any, np.random.Generator], int],
    *,
    n_trajectories: int,
    horizon: int,
    rng: np.random.Generator | int,
) -> Transitions:
    """Roll out ``policy(obs, rng) -> action`` in a Gymnasium env with a ``Discrete`` action space.

    Each trajectory lasts ``horizon`` steps or stops earlier at termination or truncation.
    Observations are stored as int64 indices for a ``Discrete`` observation space, else as
    flattened float vectors (float32 when the env returns float32, float64 otherwise); a
    ``Discrete(n, start)`` space is stored shifted to ``[0, n)``. Gymnasium's ``terminated`` and
    ``truncated`` flags are kept per transition; stopping at ``horizon`` marks the last
    transition truncated (a time limit, not a terminal state).

    Order of random draws: ``rng.integers(0, 2**31, size=n_trajectories)`` gives the reset seeds
    up front; the policy then draws from ``rng`` in rollout order (trajectory by trajectory,
    step by step). The env's own randomness comes only from its reset seed.
    """
    act_space, obs_space = env.action_space, env.observation_space
    if not isinstance(act_space, gymnasium.spaces.Discrete):
        raise ValueError(
            f"sample_env needs a Discrete action space, got {act_space}; discretise the actions "
            "with a wrapper"
        )
    if n_trajectories < 1 or horizon < 1:
        raise ValueError(
            f"need n_trajectories >= 1 and horizon >= 1, got {n_trajectories} and {horizon}"
        )
    encode = _observation_encoder(obs_space)
    gen = _as_rng(rng)
    seeds = gen.integers(0, 2**31, size=n_trajectories)
    cols: dict[str, list[Any]] = {name: [] for name in ALL_FIELDS}
    for traj, seed in enumerate(seeds):
        obs, _ = env.reset(seed=int(seed))
        for t in range(horizon):
            action = policy(obs, gen)
            if not act_space.contains(action):
                raise ValueError(f"the policy returned {action!r}, not in {act_space}")
            next_obs, _, terminated, truncated, _ = env.step(action)
            cols["states"].append(encode(obs))
            cols["actions"].append(int(action) - int(act_space.start))
            cols["next_states"].append(encode(next_obs))
            cols["trajectory_ids"].append(traj)
            cols["steps"].append(t)
            cols["terminated"].append(bool(terminated))
            cols["truncated"].append(bool(truncated) or (t == horizon - 1 and not terminated))
            obs = next_obs
            if terminated or truncated:
                break
    arrays = {k: np.asarray(v, dtype=bool if k in FLAG_FIELDS else None) for k, v in cols.items()}
    return Transitions.from_numpy(**arrays).validate(n_actions=int(act_space.n))


def _observation_encoder(space: gymnasium.Space[Any]) -> Callable[[Any], Any]:
    """How one observation is stored: an index for Discrete spaces, a float vector for Box."""
    if isinstance(space, gymnasium.spaces.Discrete):
        start = int(space.start)
        return lambda obs: int(obs) - start
    if isinstance(space, gymnasium.spaces.Box):
        dtype = np.float32 if space.dtype == np.float32 else np.float64
        return lambda obs: np.asarray(obs, dtype=dtype).reshape(-1)
    raise ValueError(
        f"sample_env stores Discrete or Box observations, got {space}; wrap the env in "
        "gymnasium.wrappers.FlattenObservation"
    )
