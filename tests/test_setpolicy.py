"""Set-policies (Section III): greedy sets, H and C membership, J*(H_pi) = C_pi."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_torch import mdp as M
from lfd_torch import setpolicy as SP
from tests.conftest import random_mdp


def test_greedy_set_uses_the_spec_tolerance() -> None:
    # max |Q| = 2 -> tol = 3e-9: 2 - 1e-9 is inside the greedy set, 2 - 1e-8 is not.
    q = torch.tensor([[2.0, 2.0 - 1e-9, 2.0 - 1e-8, -1.0]], dtype=torch.float64)
    assert SP.greedy_set(q).tolist() == [[True, True, False, False]]
    torch.testing.assert_close(
        SP.greedy_policy(q), torch.tensor([[0.5, 0.5, 0.0, 0.0]], dtype=torch.float64)
    )


def test_subset_equality_safe_exact() -> None:
    expert = torch.tensor([[True, True, False], [False, False, True]])
    safe = torch.tensor([[True, False, False], [False, False, True]])
    unsafe = torch.tensor([[False, False, True], [False, False, True]])
    assert SP.is_safe(safe, expert) and not SP.is_exact(safe, expert)
    assert SP.is_safe(expert, expert) and SP.is_exact(expert, expert)
    assert not SP.is_safe(unsafe, expert)
    assert SP.support(torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])).equal(expert)
    batch = torch.stack([safe, unsafe])
    assert SP.is_subset(batch, expert).tolist() == [True, False]


def test_in_h_follows_eq_8() -> None:
    q = torch.tensor([[1.0, 0.0], [3.0, 3.0]], dtype=torch.float64)
    assert SP.in_h(q, torch.tensor([[True, False], [True, True]]))
    assert not SP.in_h(q, torch.tensor([[True, False], [True, False]]))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_j_star_maps_h_onto_c(seed: int) -> None:
    """J*(H_pi) = C_pi: the reward J*Q makes exactly the greedy actions of Q optimal."""
    rng = np.random.default_rng(seed)
    mdp = random_mdp(rng, 8, 3, 2)
    # integer scores create ties, so set-policies with several actions per state are covered
    q = torch.as_tensor(rng.integers(0, 3, size=(8, 3)).astype(np.float64))
    pi_bar = SP.greedy_set(q)
    assert SP.in_h(q, pi_bar)
    assert SP.in_c(mdp, M.j_star(mdp, q), pi_bar)
    # and the reward of a score function with other greedy actions does not make pi_bar
    # optimal (the map is a bijection): at state 0 raise a non-greedy action above the rest,
    # or, when every action is greedy there, lower one of them
    q2 = q.clone()
    if (~pi_bar[0]).any():
        q2[0, int((~pi_bar[0]).nonzero()[0])] = q[0].max() + 1.0
    else:
        q2[0, 0] -= 1.0
    pi_bar2 = SP.greedy_set(q2)
    assert not torch.equal(pi_bar2, pi_bar)
    assert SP.in_c(mdp, M.j_star(mdp, q2), pi_bar2)
    assert not SP.in_c(mdp, M.j_star(mdp, q2), pi_bar)


def test_optimal_set_policy_of_a_state_only_constant_reward_is_everything(
    rng: np.random.Generator,
) -> None:
    mdp = random_mdp(rng, 6, 4, 2)
    everything = SP.optimal_set_policy(mdp, torch.ones(6, 4, dtype=torch.float64))
    assert everything.all()
