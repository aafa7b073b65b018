"""Shared fixtures: small random MDPs built independently of envs/ (tests of the core)."""

from __future__ import annotations

from typing import Any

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


def small_problem(seed: int = 0) -> tuple[Any, TabularMDP, Any]:
    """A d=2 Garnet's ``(Batch, mdp, garnet)``: 5 expert trajectories of 10 steps, and with them
    50 uniform ones of 5 steps as the transitions D_R."""
    from lfd_torch.data import sample_mdp, uniform_policy
    from lfd_torch.envs import make_garnet
    from lfd_torch.trainers import Batch

    g = make_garnet(2, seed=seed)
    rng = np.random.default_rng(seed)
    d_e = sample_mdp(g.mdp, g.expert_policy, n_trajectories=5, horizon=10, rng=rng)
    d_ne = sample_mdp(g.mdp, uniform_policy(100, 5), n_trajectories=50, horizon=5, rng=rng)
    return Batch(d_e, d_e + d_ne, 5, g.gamma, 100), g.mdp, g


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(autouse=True)
def _deterministic_torch() -> None:
    torch.manual_seed(0)


def cartpole_controller(obs: np.ndarray, rng: np.random.Generator | None = None) -> int:
    """A linear CartPole controller that balances for 500 steps (a stand-in expert)."""
    return int(3 * obs[2] + obs[3] + 0.1 * obs[0] + 0.3 * obs[1] > 0)


def cartpole_demos(path: Any, n_trajectories: int = 2, horizon: int = 60) -> Any:
    """``cartpole_controller``'s episodes (reset seeds from ``rng=0``) saved at ``path``."""
    import gymnasium

    from lfd_torch.data import sample_env

    env = gymnasium.make("CartPole-v1")
    data = sample_env(
        env, cartpole_controller, n_trajectories=n_trajectories, horizon=horizon, rng=0
    )
    data.save(path)
    return path
