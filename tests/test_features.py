"""Feature bases (SPEC section 3) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lfd_torch.features import (
    CoordinateFeatures,
    RBFFeatures,
    StateActionFeatures,
    TabularFeatures,
    checkerboard_centres,
)


def grid(side: int, d: int) -> np.ndarray:
    return np.stack(np.unravel_index(np.arange(side**d), (side,) * d), -1)


def test_tabular_is_one_hot() -> None:
    psi = TabularFeatures(5)
    out = psi(torch.tensor([0, 3]))
    assert out.dtype == torch.float64
    assert out.tolist() == [[1, 0, 0, 0, 0], [0, 0, 0, 1, 0]]
    assert torch.equal(psi.all_states(), torch.eye(5, dtype=torch.float64))
    with pytest.raises(TypeError, match="integer state indices"):
        psi(torch.tensor([0.5]))


def test_checkerboard_has_half_the_states() -> None:
    coords = grid(10, 2)
    centres = checkerboard_centres(coords)
    assert centres.shape == (50, 2)
    assert bool(((centres.sum(-1) % 2) == 0).all())


def test_rbf_values_by_hand() -> None:
    coords = grid(10, 2)
    psi = RBFFeatures(coords)
    assert psi.dim == 50
    # state (0, 1): centre (0, 0) at squared distance 1 -> e^-1; centre (1, 1) at 1 -> e^-1;
    # centre (0, 2) at 1 -> e^-1; centre (2, 0) at 5 -> e^-5.
    s = int(np.ravel_multi_index((0, 1), (10, 10)))
    f = psi(torch.tensor([s]))[0]
    c = psi.centres.tolist()
    assert f[c.index([0.0, 0.0])].item() == pytest.approx(math.exp(-1))
    assert f[c.index([1.0, 1.0])].item() == pytest.approx(math.exp(-1))
    assert f[c.index([2.0, 0.0])].item() == pytest.approx(math.exp(-5))
    # coordinates given directly give the same features as the index
    torch.testing.assert_close(psi(torch.tensor([[0.0, 1.0]])), psi(torch.tensor([s])))


def test_rbf_table_lookup_equals_the_formula(monkeypatch) -> None:
    """Small grids keep psi of every state as a table; an index is then a row lookup, and must
    give exactly what the formula gives (a basis too large for the table computes it)."""
    coords = grid(10, 2)
    idx = torch.tensor([0, 17, 99, 17])
    cached = RBFFeatures(coords)
    assert cached._table is not None
    monkeypatch.setattr(RBFFeatures, "TABLE_LIMIT", 0)
    direct = RBFFeatures(coords)
    assert direct._table is None
    assert torch.equal(cached(idx), direct(idx))
    assert torch.equal(
        cached(idx), direct(torch.as_tensor(coords[idx.numpy()], dtype=torch.float64))
    )


def test_state_action_kronecker_layout() -> None:
    psi = CoordinateFeatures(np.array([[2, 3], [5, 7]]))
    phi = StateActionFeatures(psi, n_actions=3)
    assert phi.dim == 6
    # psi(1) ⊗ e_2 = [5 e_2, 7 e_2] = [0, 0, 5, 0, 0, 7]
    assert phi(torch.tensor([1]), torch.tensor([2])).tolist() == [[0, 0, 5, 0, 0, 7]]
    every = phi(torch.tensor([0, 1]))
    assert every.shape == (2, 3, 6)
    torch.testing.assert_close(every[1, 2], phi(torch.tensor([1]), torch.tensor([2]))[0])


def test_tabular_is_torchs_one_hot_at_any_shape() -> None:
    psi = TabularFeatures(7)
    states = torch.tensor([[0, 6, 3], [3, 3, 1]])
    want = torch.nn.functional.one_hot(states, 7).to(torch.float64)
    assert torch.equal(psi(states), want) and psi(states).dtype == torch.float64
    assert TabularFeatures(7, dtype=torch.float32)(states).dtype == torch.float32
    assert psi(torch.zeros(0, dtype=torch.long)).shape == (0, 7)


def test_tabular_lookups_refuse_out_of_range_states() -> None:
    """Row lookups must not wrap a negative index around (one_hot refused it too)."""
    from lfd_torch.scores import LinearScore

    psi = TabularFeatures(6)
    phi = StateActionFeatures(psi, 2)
    w = torch.zeros(12, dtype=torch.float64)
    for call in (
        psi,
        lambda s: LinearScore(psi, 2)(s),
        lambda s: phi.contract(s, w),
        lambda s: RBFFeatures(grid(2, 2))(s),
    ):
        with pytest.raises(IndexError, match=r"state indices must lie in \[0, "):
            call(torch.tensor([0, -1]))
        with pytest.raises(IndexError, match="state indices"):
            call(torch.tensor([99]))
