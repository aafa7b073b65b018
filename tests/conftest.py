"""Shared fixtures: small random MDPs built independently of envs/ (tests of the core)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch.mdp import TabularMDP


def random_mdp(
    rng: np.random.Generator,
    n_states: int = 12,
    n_actions: int = 3,
    branching: int = 3,
    *,
    batch: tuple[int, ...] = (),
    gamma: float = 0.9,
) -> TabularMDP:
    """A random sparse MDP: uniform successors, Dirichlet(1) probabilities, N(0, 1) rewards."""
    shape = (*batch, n_states, n_actions)
    next_states = rng.integers(0, n_states, size=(*shape, branching))
    probs = rng.dirichlet(np.ones(branching), size=shape)
    reward = rng.normal(size=shape)
    return TabularMDP(next_states, probs, reward, gamma)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(autouse=True)
def _deterministic_torch() -> None:
    torch.manual_seed(0)
