"""Garnet MDPs on a d-dimensional grid (paper, Section V-B; SPEC section 1).

A Garnet is a random finite MDP whose states are the points of the grid ``{0..side-1}^d``: every
(state, action) pair has ``branching`` successors drawn near the state, with random probabilities,
and the expert reward ``R_E`` is 1 on a few random states. :func:`make_garnet` is a pure function
of its arguments (one ``numpy.random.Generator`` seeded by ``seed``), so a Garnet is named by its
parameters and its seed. The expert ``pi_E`` is the deterministic optimal policy of ``(P, R_E)``
(:func:`lfd_torch.mdp.solve`: policy iteration, ties to the lowest action index).

File format (``mdp.npz``, written by :meth:`Garnet.save`, read by :func:`load_mdp_npz`): exactly
the keys ``next_states [S, A, B] int64``, ``probs [S, A, B] float64``, ``reward [S, A] float64``,
``gamma`` (0-d float64) and ``coords [S, d] int64``; no pickled objects.
"""

from __future__ import annotations

import math
import operator
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lfd_torch.atomic import atomic_open
from lfd_torch.mdp import TabularMDP, solve
from lfd_torch.npz import NpzError, read_npz

__all__ = ["Garnet", "make_garnet", "grid_coords", "load_mdp_npz", "MDP_FILENAME"]

MDP_FILENAME = "mdp.npz"

# Key -> (dtype, description of the shape) of the mdp.npz format.
_NPZ_KEYS: dict[str, tuple[np.dtype, str]] = {
    "next_states": (np.dtype(np.int64), "[S, A, B]"),
    "probs": (np.dtype(np.float64), "[S, A, B]"),
    "reward": (np.dtype(np.float64), "[S, A]"),
    "gamma": (np.dtype(np.float64), "[] (0-d)"),
    "coords": (np.dtype(np.int64), "[S, d]"),
}


# --------------------------------------------------------------------------- construction
def grid_coords(n_dims: int, side: int) -> np.ndarray:
    """The points of ``{0..side-1}^n_dims`` in row-major order, int64 ``[side**n_dims, n_dims]``.

    Row ``s`` is ``numpy.unravel_index(s, (side,) * n_dims)``, so ``numpy.ravel_multi_index``
    maps a point back to its state index.
    """
    shape = (side,) * n_dims
    return np.stack(np.unravel_index(np.arange(side**n_dims), shape), axis=-1).astype(np.int64)


def _positive_int(name: str, value: object) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    try:
        out = operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}") from None
    if out < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {out}")
    return out


def _merge_duplicates(next_states: np.ndarray, probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SPEC decision: draws landing on the same state are merged, their probabilities summed.

    The B slots of every (s, a) are sorted by state index (stable); each group of equal states
    keeps its summed probability in its first slot and 0 in the others, whose ``next_states``
    entry still names the same (valid) state.
    """
    order = np.argsort(next_states, axis=-1, kind="stable")
    ns = np.take_along_axis(next_states, order, axis=-1)
    p = np.take_along_axis(probs, order, axis=-1)
    b = ns.shape[-1]
    first = np.ones(ns.shape, dtype=bool)
    first[..., 1:] = ns[..., 1:] != ns[..., :-1]
    group = np.cumsum(first, axis=-1) - 1  # group id of each slot inside its row, in [0, B)
    rows = np.arange(ns.size // b).reshape(ns.shape[:-1] + (1,))
    flat = (rows * b + group).ravel()
    sums = np.bincount(flat, weights=p.ravel(), minlength=ns.size).reshape(ns.shape)
    merged = np.where(first, np.take_along_axis(sums, group, axis=-1), 0.0)
    return ns, merged


def make_garnet(
    n_dims: int = 2,
    *,
    side: int = 10,
    n_actions: int = 5,
    branching: int = 5,
    sigma: float = 1.0,
    reward_fraction: float = 0.1,
    gamma: float = 0.9,
    seed: int = 0,
) -> Garnet:
    """Build the Garnet of SPEC section 1, a pure function of its arguments.

    With ``S = side**n_dims``, ``A = n_actions``, ``B = branching``, ``d = n_dims``, one
    ``rng = numpy.random.default_rng(seed)`` makes exactly these draws, in this order:

    1. ``z = rng.standard_normal((S, A, B, d))``: successor ``b`` of ``(s, a)`` is the grid point
       ``clip(rint(coords[s] + sigma * z[s, a, b]), 0, side - 1)``, raveled row-major
       (``numpy.ravel_multi_index``);
    2. ``u = rng.random((S, A, B - 1))``, sorted along the last axis: the probabilities are the
       gaps of ``[0, u_(1), ..., u_(B-1), 1]`` (a Dirichlet(1, ..., 1) draw);
    3. ``rng.choice(S, size=round(reward_fraction * S), replace=False)``: the reward states
       (Python's ``round``); ``R_E(s, a) = 1`` for every action of those states, 0 elsewhere.

    Then duplicate successors of each (s, a) are merged: the slots are sorted by state index
    (stable), each group of equal states keeps the summed probability in its first slot and 0 in
    the others. The expert is ``solve(mdp)``: exact policy iteration, ties to the lowest action.

    Raises:
        ValueError: if an argument is out of range (integers >= 1, ``sigma > 0``,
            ``0 <= reward_fraction <= 1``, ``0 <= gamma < 1``).
    """
    n_dims = _positive_int("n_dims", n_dims)
    side = _positive_int("side", side)
    n_actions = _positive_int("n_actions", n_actions)
    branching = _positive_int("branching", branching)
    sigma = float(sigma)
    reward_fraction = float(reward_fraction)
    gamma = float(gamma)
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a finite number > 0, got {sigma}")
    if not 0.0 <= reward_fraction <= 1.0:
        raise ValueError(f"reward_fraction must lie in [0, 1], got {reward_fraction}")
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must lie in [0, 1), got {gamma}")
    if isinstance(seed, bool):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    try:
        seed = operator.index(seed)
    except TypeError:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}") from None
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")

    s, a, b, d = side**n_dims, n_actions, branching, n_dims
    coords = grid_coords(d, side)
    rng = np.random.default_rng(seed)

    # (1) successors: a rounded, clipped N(coords[s], sigma^2 I_d) point per slot.
    # In place: at d = 5 the [S, A, B, d] temporaries would cost most of the build time.
    points = rng.standard_normal((s, a, b, d))
    points *= sigma
    points += coords[:, None, None, :]
    np.rint(points, out=points)
    np.clip(points, 0, side - 1, out=points)
    # numpy's stubs give ravel_multi_index of an array of indices their scalar overload's intp
    next_states: np.ndarray = np.ravel_multi_index(  # type: ignore[assignment]
        np.moveaxis(points.astype(np.int64), -1, 0), (side,) * d
    )
    del points

    # (2) probabilities: gaps between sorted uniform cut points of [0, 1].
    cuts = np.sort(rng.random((s, a, b - 1)), axis=-1)
    edges = np.concatenate([np.zeros((s, a, 1)), cuts, np.ones((s, a, 1))], axis=-1)
    probs = np.diff(edges, axis=-1)

    # (3) reward states, uniformly without replacement.
    reward_states = rng.choice(s, size=round(reward_fraction * s), replace=False)
    reward = np.zeros((s, a), dtype=np.float64)
    reward[reward_states] = 1.0

    next_states, probs = _merge_duplicates(next_states, probs)
    mdp = TabularMDP(torch.from_numpy(next_states), torch.from_numpy(probs), reward, gamma)
    return Garnet._from_mdp(
        mdp,
        coords,
        n_dims=d,
        side=side,
        sigma=sigma,
        reward_fraction=reward_fraction,
        seed=seed,
    )


# --------------------------------------------------------------------------- the Garnet
@dataclass(frozen=True, eq=False, repr=False)
class Garnet:
    """A Garnet MDP with its grid coordinates and its expert.

    Build one with :func:`make_garnet` or :meth:`Garnet.load`. Attributes:

    - ``mdp``: the :class:`~lfd_torch.mdp.TabularMDP` ``(P, R_E, gamma)``, float64, CPU;
    - ``coords``: int64 numpy array ``[S, d]``, the grid point of each state (row-major);
    - ``expert_q``: ``Q*_{R_E}``, float64 ``[S, A]``;
    - ``expert_policy``: the one-hot deterministic optimal policy ``[S, A]`` (ties to the lowest
      action index), from ``solve(mdp)``;
    - the construction parameters. ``sigma``, ``reward_fraction`` and ``seed`` are ``None`` for a
      Garnet read from a file, which stores the MDP and not how it was drawn.
    """

    n_dims: int
    side: int
    branching: int
    gamma: float
    sigma: float | None
    reward_fraction: float | None
    seed: int | None
    mdp: TabularMDP = field(repr=False)
    coords: np.ndarray = field(repr=False)
    expert_q: Tensor = field(repr=False)
    expert_policy: Tensor = field(repr=False)

    @classmethod
    def _from_mdp(
        cls,
        mdp: TabularMDP,
        coords: np.ndarray,
        *,
        n_dims: int,
        side: int,
        sigma: float | None,
        reward_fraction: float | None,
        seed: int | None,
    ) -> Garnet:
        solution = solve(mdp)
        coords = np.array(coords, dtype=np.int64)  # private copy, frozen
        coords.flags.writeable = False
        return cls(
            n_dims=n_dims,
            side=side,
            branching=mdp.branching,
            gamma=float(mdp.gamma),
            sigma=sigma,
            reward_fraction=reward_fraction,
            seed=seed,
            mdp=mdp,
            coords=coords,
            expert_q=solution.q,
            expert_policy=solution.policy,
        )

    def __repr__(self) -> str:
        return (
            f"Garnet(n_dims={self.n_dims}, side={self.side}, n_actions={self.n_actions}, "
            f"branching={self.branching}, sigma={self.sigma}, "
            f"reward_fraction={self.reward_fraction}, gamma={self.gamma}, seed={self.seed})"
        )

    @property
    def n_states(self) -> int:
        return self.mdp.n_states

    @property
    def n_actions(self) -> int:
        return self.mdp.n_actions

    @property
    def expert_actions(self) -> Tensor:
        """The expert's action in every state, int64 ``[S]``."""
        return self.expert_policy.argmax(-1)

    def transferred(self, *, seed: int | None = None, gamma: float | None = None) -> Garnet:
        """The target of a reward-transfer experiment (docs/spec.md section 9): the successors and
        probabilities of the Garnet built with ``seed`` (same ``n_dims``, side, actions,
        branching and sigma) with this Garnet's reward, and ``gamma`` instead of this Garnet's
        discount when given. Its expert is the optimal policy of the target."""
        if seed is None and gamma is None:
            raise ValueError("a transfer target needs a new seed, a new gamma, or both")
        if gamma is not None and not (math.isfinite(gamma) and 0.0 <= gamma < 1.0):
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        if seed is not None and self.sigma is None:
            raise ValueError(
                "this Garnet was loaded from a file without its construction settings (sigma); "
                "build it with make_garnet to transfer it to another seed"
            )
        dynamics = self.mdp
        if seed is not None:
            dynamics = make_garnet(
                self.n_dims,
                side=self.side,
                n_actions=self.n_actions,
                branching=self.branching,
                sigma=self.sigma,  # type: ignore[arg-type]
                gamma=self.gamma,
                seed=seed,
            ).mdp
        mdp = TabularMDP(
            dynamics.next_states,
            dynamics.probs,
            self.mdp.reward,
            self.gamma if gamma is None else gamma,
        )
        return type(self)._from_mdp(
            mdp,
            self.coords,
            n_dims=self.n_dims,
            side=self.side,
            sigma=self.sigma,
            reward_fraction=self.reward_fraction,
            seed=None,
        )

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the MDP and coordinates to ``mdp.npz`` atomically; return the file's path.

        ``path`` is either a file name ending in ``.npz`` or a directory (created if needed), in
        which case the file is ``path / "mdp.npz"``. The file is written to a temporary file in
        the same directory and moved into place with ``os.replace``, so a reader never sees a
        half-written file.
        """
        target = Path(path)
        if target.suffix != ".npz":
            target.mkdir(parents=True, exist_ok=True)
            target = target / MDP_FILENAME
        arrays = {
            "next_states": self.mdp.next_states.cpu().numpy().astype(np.int64),
            "probs": self.mdp.probs.cpu().numpy().astype(np.float64),
            "reward": self.mdp.reward.cpu().numpy().astype(np.float64),
            "gamma": np.asarray(float(self.mdp.gamma), dtype=np.float64),
            "coords": np.asarray(self.coords, dtype=np.int64),
        }
        with atomic_open(target) as f:
            # ** of a dict also matches allow_pickle: bool for mypy, not at run time
            np.savez(f, **arrays)  # type: ignore[arg-type]
        return target

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Garnet:
        """Read a Garnet written by :meth:`save` (a ``.npz`` file, or a directory holding
        ``mdp.npz``) and recompute its expert with ``solve``.

        Raises:
            ValueError: if the file is not a valid ``mdp.npz`` (see :func:`load_mdp_npz`) or its
                ``coords`` are not the row-major grid ``{0..side-1}^d`` of its ``S`` states.
        """
        mdp, coords = load_mdp_npz(path)
        s, d = coords.shape
        side = int(coords.max()) + 1 if coords.size else 0
        if side < 1 or side**d != s or not np.array_equal(coords, grid_coords(d, side)):
            raise ValueError(
                f"{_resolve(path)}: coords [{s}, {d}] are not the row-major grid "
                f"{{0..side-1}}^{d} of a Garnet with {s} states; write them with "
                "lfd_torch.envs.garnet.grid_coords(d, side)"
            )
        return cls._from_mdp(
            mdp, coords, n_dims=d, side=side, sigma=None, reward_fraction=None, seed=None
        )


# --------------------------------------------------------------------------- file format
def _resolve(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    return p / MDP_FILENAME if p.is_dir() else p


def load_mdp_npz(path: str | os.PathLike[str]) -> tuple[TabularMDP, np.ndarray]:
    """Read an ``mdp.npz`` file (or a directory holding one) as ``(TabularMDP, coords)``.

    Loads with ``allow_pickle=False`` (a file can never run code), then checks the keys, dtypes
    and shapes of the format in the module docstring; keys beyond those are ignored. The
    ``TabularMDP`` constructor then checks the probabilities and successor range.

    Raises:
        FileNotFoundError: if there is no such file.
        ValueError: naming the missing key, bad dtype or shape, and how to fix it.
    """
    file = _resolve(path)
    if not file.exists():
        raise FileNotFoundError(f"no such file: {file}")
    try:
        found = read_npz(file, names=_NPZ_KEYS)  # member by member, sizes checked first
    except NpzError as err:
        raise ValueError(
            f"{err}; write it with Garnet.save (numpy.savez of plain arrays)"
        ) from None
    missing = [k for k in _NPZ_KEYS if k not in found]
    if missing:
        raise ValueError(
            f"{file} lacks key(s) {missing} (found {sorted(found)}); an mdp.npz needs "
            + ", ".join(f"{k} {shape} {dt}" for k, (dt, shape) in _NPZ_KEYS.items())
        )
    arrays: dict[str, np.ndarray] = {}
    for key, (dtype, shape) in _NPZ_KEYS.items():
        arr = found[key]
        if arr.dtype != dtype:
            raise ValueError(
                f"{file}: key {key!r} has dtype {arr.dtype}, expected {dtype} {shape}; "
                f"convert it with .astype(numpy.{dtype})"
            )
        arrays[key] = arr
    ns, p, r, g, coords = (arrays[k] for k in _NPZ_KEYS)
    if ns.ndim != 3:
        raise ValueError(f"{file}: next_states must have shape [S, A, B], got {ns.shape}")
    if p.shape != ns.shape:
        raise ValueError(
            f"{file}: probs has shape {p.shape} but next_states has {ns.shape}; "
            "they must match slot for slot ([S, A, B])"
        )
    if r.shape != ns.shape[:2]:
        raise ValueError(f"{file}: reward must have shape [S, A] = {ns.shape[:2]}, got {r.shape}")
    if g.shape != ():
        raise ValueError(
            f"{file}: gamma must be a 0-d array (numpy.asarray(0.9)), got shape {g.shape}"
        )
    if not (np.isfinite(g) and 0.0 <= float(g) < 1.0):
        raise ValueError(f"{file}: gamma must be a number in [0, 1), got {g}")
    if coords.ndim != 2 or coords.shape[0] != ns.shape[0] or coords.shape[1] < 1:
        raise ValueError(
            f"{file}: coords must have shape [S, d] = [{ns.shape[0]}, d >= 1], got {coords.shape}"
        )
    try:
        mdp = TabularMDP(torch.from_numpy(ns), torch.from_numpy(p), torch.from_numpy(r), float(g))
    except ValueError as err:
        raise ValueError(f"{file}: {err}") from None
    return mdp, coords
