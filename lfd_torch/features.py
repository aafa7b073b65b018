"""Feature bases as ``torch.nn.Module``s (SPEC section 3).

State features ``psi(s)`` map a batch of states to ``[N, k]``; state-action features are
``phi(s, a) = psi(s) ⊗ e_a`` (Kronecker product, index ``j * A + a``). States are given as integer
indices ``[N]``; :class:`RBFFeatures` also takes coordinates ``[N, d]`` (float), so the same basis
serves tabular models and continuous observations.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

__all__ = [
    "StateFeatures",
    "TabularFeatures",
    "RBFFeatures",
    "CoordinateFeatures",
    "ObservationFeatures",
    "StateActionFeatures",
    "checkerboard_centres",
    "state_index",
    "TabledFeatures",
    "tabled",
]


def _tensor(x: np.ndarray | Tensor, dtype: torch.dtype | None = None) -> Tensor:
    """A private copy as a tensor (numpy arrays may be read-only; tensors are not aliased)."""
    if isinstance(x, Tensor):
        return x.detach().clone().to(dtype or x.dtype)
    return torch.as_tensor(np.array(x), dtype=dtype)


class StateFeatures(nn.Module):
    """Base class: ``forward(states) -> [N, dim]``; ``dim`` is the number of features."""

    dim: int
    n_states: int | None

    def all_states(self) -> Tensor:
        """``psi`` of every state, ``[S, dim]`` (tabular models only)."""
        if self.n_states is None:
            raise ValueError(f"{type(self).__name__} was built without a state count")
        device = next(iter(self.buffers()), torch.empty(0)).device
        return self(torch.arange(self.n_states, device=device))


class TabularFeatures(StateFeatures):
    """``psi(s) = one-hot(s)``, dimension N_S; built per batch, never as an S x S table."""

    n_states: int
    _anchor: Tensor

    def __init__(self, n_states: int, *, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        if n_states < 1:
            raise ValueError(f"n_states must be >= 1, got {n_states}")
        self.n_states = self.dim = int(n_states)
        self.dtype = dtype
        self.register_buffer("_anchor", torch.empty(0, dtype=dtype), persistent=False)

    def forward(self, states: Tensor) -> Tensor:
        if states.dtype.is_floating_point:
            raise TypeError("TabularFeatures takes integer state indices, got floating states")
        idx = state_index(states, self.n_states)
        # one_hot(...).to(dtype) without its int64 table: the same 0s and 1s in one pass
        out = torch.zeros(*idx.shape, self.n_states, dtype=self.dtype, device=self._anchor.device)
        return out.scatter_(-1, idx.unsqueeze(-1), 1.0)


def state_index(states: Tensor, n_states: int) -> Tensor:
    """``states`` as indices into an ``[n_states, ...]`` table, refusing what torch would wrap
    (negative indices) or fail on with a less clear message (indices past the end)."""
    idx = states.long()
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= n_states):
        raise IndexError(
            f"state indices must lie in [0, {n_states}), got {int(idx.min())}..{int(idx.max())}"
        )
    return idx


def checkerboard_centres(coords: np.ndarray | Tensor) -> Tensor:
    """SPEC decision: the RBF centres are the grid states whose coordinate sum is even."""
    c = _tensor(coords)
    return c[(c.sum(-1) % 2) == 0]


class RBFFeatures(StateFeatures):
    """``psi_j(s) = exp(-||coords[s] - c_j||^2 / sigma_phi)`` (no factor 2, as in the paper).

    Args:
        coords: ``[S, d]`` grid coordinates of the states (indices map through it).
        centres: ``[k, d]``; default: :func:`checkerboard_centres` (N_S / 2 of them).
        sigma: ``sigma_phi`` (SPEC: 1).
    """

    n_states: int
    coords: Tensor
    centres: Tensor
    _table: Tensor | None

    def __init__(
        self,
        coords: np.ndarray | Tensor,
        *,
        centres: np.ndarray | Tensor | None = None,
        sigma: float = 1.0,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        if sigma <= 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        coords_t = _tensor(coords, dtype)
        if coords_t.dim() != 2:
            raise ValueError(f"coords must be [S, d], got shape {tuple(coords_t.shape)}")
        centres_t = checkerboard_centres(coords) if centres is None else centres
        self.register_buffer("coords", coords_t)
        self.register_buffer("centres", _tensor(centres_t, dtype))
        self.sigma = float(sigma)
        self.n_states = coords_t.shape[0]
        self.dim = self.centres.shape[0]
        # psi of every grid state, computed once when it is small (d=2: 100 x 50, d=3:
        # 1000 x 500): a state index is then a row lookup, the same numbers as the formula
        table = None
        if self.n_states * self.dim <= self.TABLE_LIMIT:
            table = self._rbf(self.coords)
        self.register_buffer("_table", table, persistent=False)

    # the largest ``N_S x k`` table kept in memory (entries; 32 MiB of float64)
    TABLE_LIMIT = 4_194_304

    # the largest ``[N, k, d]`` difference tensor built at once (entries; 32 MiB of float64):
    # beyond it the rows are computed in chunks (the same numbers, element by element)
    CHUNK_LIMIT = 4_194_304

    def _rbf_rows(self, x: Tensor) -> Tensor:
        sq = ((x.unsqueeze(-2) - self.centres) ** 2).sum(-1)
        return torch.exp(-sq / self.sigma)

    def _rbf(self, x: Tensor) -> Tensor:
        per_row = self.dim * x.shape[-1]
        if x.dim() != 2 or x.shape[0] * per_row <= self.CHUNK_LIMIT:
            return self._rbf_rows(x)
        # d = 4: 10^4 states x 5,000 centres x 4 coordinates would be a 1.6 GB temporary
        step = max(1, self.CHUNK_LIMIT // per_row)
        out = torch.empty(x.shape[0], self.dim, dtype=x.dtype, device=x.device)
        for i in range(0, len(x), step):
            out[i : i + step] = self._rbf_rows(x[i : i + step])
        return out

    def forward(self, states: Tensor) -> Tensor:
        if not states.dtype.is_floating_point and self._table is not None:
            return self._table[state_index(states, self.n_states)]
        x = states.to(self.coords) if states.dtype.is_floating_point else self.coords[states]
        if x.shape[-1] != self.coords.shape[-1]:
            raise ValueError(
                f"RBFFeatures expects coordinates of dimension {self.coords.shape[-1]}, "
                f"got {tuple(states.shape)}"
            )
        return self._rbf(x)


class CoordinateFeatures(StateFeatures):
    """``psi(s) = coords[s]`` (raw grid coordinates, e.g. for an MLP Q-network or a tree)."""

    n_states: int
    coords: Tensor

    def __init__(self, coords: np.ndarray | Tensor, *, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        self.register_buffer("coords", _tensor(coords, dtype))
        self.n_states = self.coords.shape[0]
        self.dim = self.coords.shape[1]

    def forward(self, states: Tensor) -> Tensor:
        return states.to(self.coords) if states.dtype.is_floating_point else self.coords[states]


class ObservationFeatures(StateFeatures):
    """``psi(x) = (x - shift) / scale`` for observation vectors ``[N, dim]`` of an env without a
    tabular model (``shift`` 0 and ``scale`` 1 unless given; :meth:`standardized` fits them).

    ``shift`` and ``scale`` are buffers: they are saved in the score function's state dict, so
    a reloaded Q-network sees its inputs as it was trained on them.
    """

    shift: Tensor
    scale: Tensor

    def __init__(
        self,
        dim: int,
        *,
        dtype: torch.dtype = torch.float64,
        shift: Tensor | None = None,
        scale: Tensor | None = None,
    ) -> None:
        super().__init__()
        self.dim, self.n_states, self.dtype = int(dim), None, dtype
        shift = torch.zeros(self.dim) if shift is None else torch.as_tensor(shift).reshape(-1)
        scale = torch.ones(self.dim) if scale is None else torch.as_tensor(scale).reshape(-1)
        if shift.shape != (self.dim,) or scale.shape != (self.dim,):
            raise ValueError(f"shift and scale must have {self.dim} entries")
        if not bool(torch.isfinite(shift).all() and torch.isfinite(scale).all()) or bool(
            (scale <= 0).any()
        ):
            raise ValueError("shift must be finite and scale finite and > 0")
        self.register_buffer("shift", shift.to(torch.float64))
        self.register_buffer("scale", scale.to(torch.float64))

    @classmethod
    def standardized(
        cls, observations: Tensor, *, dtype: torch.dtype = torch.float64, floor: float = 1e-6
    ) -> ObservationFeatures:
        """Features that map ``observations`` ``[N, dim]`` to zero mean and unit std per
        coordinate (a constant coordinate keeps scale 1, so it is only shifted)."""
        x = observations.to(torch.float64)
        std = x.std(0, unbiased=False)
        return cls(
            x.shape[1], dtype=dtype, shift=x.mean(0), scale=torch.where(std > floor, std, 1.0)
        )

    def forward(self, states: Tensor) -> Tensor:
        if not states.dtype.is_floating_point or states.shape[-1] != self.dim:
            raise ValueError(
                f"ObservationFeatures expects float observations [N, {self.dim}], "
                f"got {states.dtype} {tuple(states.shape)}"
            )
        return ((states.to(torch.float64) - self.shift) / self.scale).to(self.dtype)


class TabledFeatures(StateFeatures):
    """``psi`` of every state computed once and read by index (integer states; float inputs go
    to ``base``): for a basis that does not keep its own table (a d = 4 RBF basis, 10^4 x 5,000
    entries, 400 MB) but is evaluated at every state many times in one fit. The same numbers."""

    n_states: int
    table: Tensor

    def __init__(self, base: StateFeatures) -> None:
        super().__init__()
        if base.n_states is None:
            raise ValueError("TabledFeatures needs a basis with a state count")
        self.base = base
        self.n_states, self.dim = int(base.n_states), base.dim
        self.register_buffer("table", base.all_states(), persistent=False)

    def forward(self, states: Tensor) -> Tensor:
        if states.dtype.is_floating_point:
            return self.base(states)
        return self.table[state_index(states, self.n_states)]


def tabled(psi: StateFeatures, limit: int = 67_108_864) -> StateFeatures:
    """``psi`` itself if it is tabular, keeps its own table or would need more than ``limit``
    entries (512 MiB of float64), else :class:`TabledFeatures` of it."""
    if isinstance(psi, TabularFeatures | TabledFeatures) or psi.n_states is None:
        return psi
    if getattr(psi, "_table", None) is not None or psi.n_states * psi.dim > limit:
        return psi
    return TabledFeatures(psi)


# the largest ``[N, k]`` block of state features :meth:`StateActionFeatures.contract` builds at
# once (entries; 32 MiB of float64)
CONTRACT_LIMIT = 4_194_304


class StateActionFeatures(nn.Module):
    """``phi(s, a) = psi(s) ⊗ e_a``, dimension ``psi.dim * n_actions``.

    ``forward(states)`` gives every action's features ``[N, A, dim]``;
    ``forward(states, actions)`` gives ``[N, dim]`` for the chosen actions.
    """

    def __init__(self, psi: StateFeatures, n_actions: int) -> None:
        super().__init__()
        if n_actions < 1:
            raise ValueError(f"n_actions must be >= 1, got {n_actions}")
        self.psi = psi
        self.n_actions = int(n_actions)
        self.dim = psi.dim * self.n_actions

    def expected(self, states: Tensor, probs: Tensor) -> Tensor:
        """``sum_a pi(a|s) phi(s, a) = psi(s) ⊗ pi(.|s)``, ``[N, dim]``, without the
        ``[N, A, dim]`` tensor of every action."""
        f = self.psi(states)
        return (f.unsqueeze(-1) * probs.to(f.dtype).unsqueeze(-2)).flatten(-2)

    def contract(self, states: Tensor, weight: Tensor) -> Tensor:
        """``phi(s, a)^T W`` for every action, ``[N, A, *W.shape[1:]]``, as ``psi(s)^T W_a``:
        the cost of one ``[N, k] x [k, ...]`` product instead of ``[N, A, k * A]`` (for a
        tabular psi, one-hot rows: a row lookup)."""
        w = weight.reshape(self.psi.dim, self.n_actions, *weight.shape[1:])
        if isinstance(self.psi, TabularFeatures) and not states.dtype.is_floating_point:
            return w[state_index(states, self.psi.n_states)]
        step = max(1, CONTRACT_LIMIT // max(1, self.psi.dim))
        if len(states) <= step:
            f = self.psi(states).to(weight.dtype)
            return torch.einsum("nk,ka...->na...", f, w)
        # many states of a wide basis (d = 4 RBF: [10^4, 5,000]): psi(s) a chunk at a time
        return torch.cat(
            [
                torch.einsum("nk,ka...->na...", self.psi(states[i : i + step]).to(w.dtype), w)
                for i in range(0, len(states), step)
            ]
        )

    def forward(self, states: Tensor, actions: Tensor | None = None) -> Tensor:
        f = self.psi(states)  # [N, k]
        if actions is not None:
            # the row of the chosen action only: psi_j(s) * [a' = a], the products the
            # [N, A, k*A] table of every action holds at its row a (without building it)
            hot = nn.functional.one_hot(actions.long(), self.n_actions).to(f.dtype)
            return (f.unsqueeze(-1) * hot.unsqueeze(-2)).flatten(-2)
        eye = torch.eye(self.n_actions, dtype=f.dtype, device=f.device)
        return (f.unsqueeze(-2).unsqueeze(-1) * eye.unsqueeze(-2)).flatten(-2)  # [N, A, k*A]
