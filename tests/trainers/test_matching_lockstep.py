"""Proj, MWAL and MMP in lockstep give each fit's own result, bit for bit.

The truth is :meth:`Trainer.fit` one problem at a time. :func:`~lfd_torch.trainers.batched.
fit_many` runs the trajectory-matching fits of one model in lockstep, their exact solves and
feature expectations as one batched program (:func:`~lfd_torch.mdp.solve_each`,
:func:`~lfd_torch.occupancy.exact_mean_feature_values_each`); each piece is checked against its
one-problem counterpart on Garnets at d = 2 (dense LU) and d = 3 (the CPU sweeps), with start
policies and tied rewards.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch.data import Batch, sample_mdp, uniform_policy
from lfd_torch.envs import make_garnet
from lfd_torch.features import TabularFeatures
from lfd_torch.mdp import fast_method, solve, solve_each
from lfd_torch.occupancy import exact_mean_feature_values, exact_mean_feature_values_each
from lfd_torch.setpolicy import greedy_policy
from lfd_torch.solvers import ExactSolver, feature_expectations_many, solve_many
from lfd_torch.trainers import MMPTrainer, MWALTrainer, ProjTrainer
from lfd_torch.trainers.batched import fit_many
from lfd_torch.trainers.trajectory_matching import lockstep_matchable, reward_features_of

GARNETS = {d: make_garnet(d, gamma=0.9, seed=3) for d in (2, 3)}


def bits(x: torch.Tensor) -> torch.Tensor:
    return x.detach().to(torch.float64).contiguous().view(torch.int64)


def _rewards(d: int, n: int, seed: int) -> torch.Tensor:
    mdp = GARNETS[d].mdp
    gen = torch.Generator().manual_seed(seed)
    r = torch.rand(n, mdp.n_states, mdp.n_actions, generator=gen, dtype=torch.float64)
    r[1] = (r[1] * 4).round() / 4  # many tied actions
    r[2] = 0.0  # every action ties everywhere
    return r


@pytest.mark.parametrize("d", [2, 3])
def test_solve_each_is_solve_one_by_one(d: int) -> None:
    mdp = GARNETS[d].mdp
    s, a = mdp.n_states, mdp.n_actions
    rewards = _rewards(d, 5, seed=d)
    gen = torch.Generator().manual_seed(1)
    inits = [None, torch.randint(0, a, (s,), generator=gen), None, torch.zeros(s).long(), None]
    method = fast_method(mdp)
    assert method == ("auto" if d == 2 else "csr")  # both lockstep routes are exercised
    each = solve_each(mdp, rewards, init=inits, method=method)
    for i in range(5):
        one = solve(mdp, rewards[i], init=inits[i], method=method)
        assert torch.equal(bits(each[i].q), bits(one.q))
        assert torch.equal(each[i].policy, one.policy)
        assert each[i].iterations == one.iterations


def test_solve_each_loops_where_it_cannot_batch_and_checks_its_input() -> None:
    mdp = GARNETS[2].mdp
    rewards = _rewards(2, 3, seed=5)
    each = solve_each(mdp, rewards, method="richardson")  # torch sweeps: one problem at a time
    for i in range(3):
        assert torch.equal(bits(each[i].q), bits(solve(mdp, rewards[i], method="richardson").q))
    with pytest.raises(ValueError, match=r"rewards must be \[n, S, A\]"):
        solve_each(mdp, rewards[0])
    with pytest.raises(ValueError, match="one entry per reward"):
        solve_each(mdp, rewards, init=[None])
    with pytest.raises(ValueError, match=r"init must hold actions in \[0, 5\)"):
        solve_each(mdp, rewards, init=[None, torch.full((100,), 7), None])
    with pytest.raises(ValueError, match="one MDP and many rewards"):
        solve_each(mdp.stack([mdp, mdp]), rewards)


@pytest.mark.parametrize("d", [2, 3])
def test_feature_expectations_each_are_one_by_one(d: int) -> None:
    g = GARNETS[d]
    mdp = g.mdp
    xi = reward_features_of(TabularFeatures(mdp.n_states), mdp.n_states, mdp.n_actions)
    assert isinstance(xi, torch.Tensor)
    # deterministic and stochastic (tied) policies: chains of two widths
    policies = torch.stack(
        [greedy_policy(solve(mdp, r).q) for r in _rewards(d, 4, seed=7)]
        + [uniform_policy(mdp.n_states, mdp.n_actions), g.expert_policy.to(torch.float64)]
    )
    each = exact_mean_feature_values_each(mdp, policies, xi)
    for pi, mu in zip(policies, each, strict=True):
        assert torch.equal(bits(mu), bits(exact_mean_feature_values(mdp, pi, xi)))


def test_solvers_of_other_models_are_not_mixed() -> None:
    """solve_many groups exact solvers by model; a solver of another Garnet is solved alone."""
    other = make_garnet(2, gamma=0.9, seed=4).mdp
    mdp = GARNETS[2].mdp
    xi = reward_features_of(TabularFeatures(100), 100, 5)
    solvers = [ExactSolver(mdp, xi), ExactSolver(other, xi), ExactSolver(mdp.to("cpu"), xi)]
    lone = [ExactSolver(mdp, xi), ExactSolver(other, xi), ExactSolver(mdp, xi)]
    rewards = list(_rewards(2, 3, seed=0))
    got = solve_many(solvers, rewards)
    mus = feature_expectations_many(solvers, got)
    for solver, r, p, mu in zip(lone, rewards, got, mus, strict=True):
        want = solver.solve(r)
        assert torch.equal(p, want)
        assert torch.equal(bits(mu), bits(solver.feature_expectations(want)))
    assert [s.calls for s in solvers] == [1, 1, 1]
    with pytest.raises(ValueError, match="one reward per solver"):
        solve_many(solvers, rewards[:2])


def _batches(d: int) -> list[Batch]:
    g = GARNETS[d]
    out = []
    for i, h in enumerate((5, 20, 60)):
        rng = np.random.default_rng(100 + i)
        d_e = sample_mdp(g.mdp, g.expert_policy, n_trajectories=3, horizon=h, rng=rng)
        uni = uniform_policy(g.n_states, g.n_actions)
        d_ne = sample_mdp(g.mdp, uni, n_trajectories=40, horizon=5, rng=rng)
        out.append(Batch(d_e, d_e + d_ne, g.n_actions, 0.9, g.n_states))
    return out


def _trainers(d: int, n_data: int, n_iterations: int) -> list:
    psi = TabularFeatures(GARNETS[d].n_states)
    kinds = (ProjTrainer, MWALTrainer, MMPTrainer)
    return [kind(features=psi, n_iterations=n_iterations) for kind in kinds for _ in range(n_data)]


@pytest.mark.parametrize(
    ("d", "known", "n_data", "n_iterations"),
    [(2, True, 3, 4), (3, True, 2, 3), (2, False, 1, 2)],  # LSPI solves stay per problem
)
def test_fit_many_runs_matching_fits_as_their_own_fits(
    d: int, known: bool, n_data: int, n_iterations: int
) -> None:
    """Proj, MWAL and MMP on a few data sets each, one fit_many call against one fit each."""
    g = GARNETS[d]
    batches = _batches(d)[:n_data] * 3
    mdps = [g.mdp if known else None] * len(batches)
    many = fit_many(_trainers(d, n_data, n_iterations), batches, mdps=mdps)
    fresh = _trainers(d, n_data, n_iterations)
    alone = [t.fit(b, mdp=m) for t, b, m in zip(fresh, batches, mdps, strict=True)]
    for got, want in zip(many, alone, strict=True):
        assert torch.equal(bits(got.policy), bits(want.policy))
        assert torch.equal(bits(got.reward), bits(want.reward))
        assert got.history == want.history
        keep = {k: v for k, v in got.metrics.items() if k != "seconds"}
        assert keep == {k: v for k, v in want.metrics.items() if k != "seconds"}
        assert got.policy_suffix == want.policy_suffix
        assert got.metrics["seconds"] > 0


def test_a_subclass_with_its_own_loop_is_fitted_alone() -> None:
    psi = TabularFeatures(100)

    class OwnLoop(ProjTrainer):
        def finish(self, score, batch, mdp):  # type: ignore[no-untyped-def]
            result = super().finish(score, batch, mdp)
            result.metrics["own"] = 1.0
            return result

    class OwnHooks(ProjTrainer):  # hooks only: still in lockstep
        pass

    assert not lockstep_matchable(OwnLoop(features=psi))
    assert lockstep_matchable(OwnHooks(features=psi))
    batches = _batches(2)[:2]
    out = fit_many(
        [OwnLoop(features=psi, n_iterations=2), OwnHooks(features=psi, n_iterations=2)],
        batches,
        mdps=[GARNETS[2].mdp] * 2,
    )
    assert out[0].metrics["own"] == 1.0 and "own" not in out[1].metrics
