"""Large Garnets (d = 4: 10^4 states, 5 * 10^4 pairs) without tables of the size of the basis.

Above :data:`lfd_torch.batch_rl.DENSE_LIMIT` the trajectory-matching algorithms and SCIRL hold the
reward features implicitly (:class:`~lfd_torch.solvers.RewardFeatureTable`) and solve LSTD-mu and
LSPI in the sample space (:class:`~lfd_torch.batch_rl.KernelSystem`). Those paths are forced here
on d = 2 problems (``implicit=True`` / ``dual=True``) and compared with the dense ones, which d <= 3
keeps using; the slow test runs a d = 4 fit of each algorithm in a subprocess under a memory bound.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from lfd_torch.batch_rl import (
    KernelFeatureExpectations,
    KernelSystem,
    LinearFeatureExpectations,
    lspi,
    lstd_mu,
    mean_lstd_mu_dual,
)
from lfd_torch.features import (
    RBFFeatures,
    StateActionFeatures,
    TabledFeatures,
    TabularFeatures,
    tabled,
)
from lfd_torch.solvers import ExactSolver, RewardFeatureTable, mean_feature_expectation
from lfd_torch.trainers.mmp import MMPTrainer
from lfd_torch.trainers.mwal import MWALTrainer
from lfd_torch.trainers.proj import ProjTrainer
from lfd_torch.trainers.scirl import SCIRLTrainer
from lfd_torch.trainers.trajectory_matching import make_reward_features, reward_feature_table
from tests.conftest import small_problem

torch.set_num_threads(1)

ALGOS = {"proj": ProjTrainer, "mwal": MWALTrainer, "mmp": MMPTrainer}


@pytest.fixture(scope="module")
def problem():
    return small_problem(0)


def _psi(kind: str, garnet) -> TabularFeatures | RBFFeatures:
    return TabularFeatures(100) if kind == "tabular" else RBFFeatures(garnet.coords)


def _close(a: torch.Tensor, b: torch.Tensor, rtol: float = 1e-9) -> None:
    scale = max(float(b.abs().max()), 1e-300)
    assert a.shape == b.shape
    assert float((a - b).abs().max()) <= rtol * scale


# ---------------------------------------------------------------- features
@pytest.mark.parametrize("basis", ["tabular", "rbf"])
def test_state_action_features_of_given_actions_bit_for_bit(problem, basis) -> None:
    batch, _, garnet = problem
    phi = StateActionFeatures(_psi(basis, garnet), 5)
    s, a = batch.transitions.states, batch.transitions.actions
    every = phi(s)  # [N, A, k A]
    gathered = every[torch.arange(len(s)), a]
    assert torch.equal(phi(s, a), gathered)


def test_rbf_chunks_bit_for_bit(problem, monkeypatch) -> None:
    _, _, garnet = problem
    psi = RBFFeatures(garnet.coords)
    x = psi.coords
    whole = psi._rbf(x)
    monkeypatch.setattr(RBFFeatures, "CHUNK_LIMIT", 7 * psi.dim * x.shape[1])
    assert torch.equal(psi._rbf(x), whole)


def test_tabled_features_bit_for_bit(problem, monkeypatch) -> None:
    _, _, garnet = problem
    monkeypatch.setattr(RBFFeatures, "TABLE_LIMIT", 0)  # as a d = 4 basis: no table of its own
    psi = RBFFeatures(garnet.coords)
    assert psi._table is None
    table = tabled(psi)
    assert isinstance(table, TabledFeatures) and tabled(TabularFeatures(100)).dim == 100
    states = torch.tensor([3, 0, 99, 3])
    assert torch.equal(table(states), psi(states))
    x = torch.tensor(np.array(garnet.coords[:5]), dtype=torch.float64)
    assert torch.equal(table(x), psi(x))


def test_contract_chunks(problem, monkeypatch) -> None:
    import lfd_torch.features as features

    _, _, garnet = problem
    phi = StateActionFeatures(RBFFeatures(garnet.coords), 5)
    w = torch.randn(phi.dim, 3, dtype=torch.float64)
    states = torch.arange(100)
    whole = phi.contract(states, w)
    monkeypatch.setattr(features, "CONTRACT_LIMIT", 13 * phi.psi.dim)
    _close(phi.contract(states, w), whole, 1e-13)


# ---------------------------------------------------------------- the implicit xi table
@pytest.mark.parametrize("basis", ["tabular", "rbf"])
@pytest.mark.parametrize("kind", ["state", "state-action"])
def test_reward_feature_table_matches_dense(problem, basis, kind) -> None:
    _, mdp, garnet = problem
    psi = _psi(basis, garnet)
    dense = reward_feature_table(make_reward_features(psi, 5, kind), 100, 5)  # type: ignore[arg-type]
    table = RewardFeatureTable(psi, 100, 5, kind)
    assert table.shape == dense.shape
    assert torch.equal(table.dense(), dense)
    assert table.min() == float(dense.min()) and table.max() == float(dense.max())
    theta = torch.randn(dense.shape[-1], dtype=torch.float64)
    _close(table.reward(theta), dense @ theta, 1e-13)
    pi = torch.softmax(torch.randn(100, 5, dtype=torch.float64), -1)
    y = torch.rand(100, dtype=torch.float64)
    _close(table.weighted_sum(y, pi), torch.einsum("s,sa,sak->k", y, pi, dense), 1e-13)
    exact_dense, exact_implicit = ExactSolver(mdp, dense), ExactSolver(mdp, table)
    _close(exact_implicit.feature_expectations(pi), exact_dense.feature_expectations(pi), 1e-11)


# ---------------------------------------------------------------- LSTD in the sample space
def _with_terminals(data, seed: int = 0):
    rng = np.random.default_rng(seed)
    flags = torch.as_tensor(rng.random(len(data)) < 0.1)
    return dataclasses.replace(data, terminated=flags)


@pytest.mark.parametrize("basis", ["tabular", "rbf"])
@pytest.mark.parametrize("kind", ["state", "state-action"])
@pytest.mark.parametrize("terminals", [False, True])
def test_lstd_mu_dual_matches_primal(problem, basis, kind, terminals) -> None:
    batch, _, garnet = problem
    phi = StateActionFeatures(_psi(basis, garnet), 5)
    xi = make_reward_features(phi.psi, 5, kind)  # type: ignore[arg-type]
    data = _with_terminals(batch.transitions) if terminals else batch.transitions
    expert = _with_terminals(batch.expert, 1) if terminals else batch.expert
    pi = torch.softmax(torch.randn(100, 5, dtype=torch.float64), -1)
    states = torch.arange(100)
    for d, policy in ((expert, None), (data, lambda s: pi[s])):
        primal = lstd_mu(d, phi, xi, 0.9, policy=policy, dual=False)
        dual = lstd_mu(d, phi, xi, 0.9, policy=policy, dual=True)
        assert isinstance(primal, LinearFeatureExpectations)
        assert isinstance(dual, KernelFeatureExpectations)
        _close(dual.omega, primal.omega)
        _close(dual(states), primal(states))
        _close(dual(d.states, d.actions), primal(d.states, d.actions))
        theta = torch.randn(primal.omega.shape[1], dtype=torch.float64)
        _close(dual.dot(states, theta), primal.dot(states, theta))
    system = KernelSystem.of(data, phi)
    mean = mean_lstd_mu_dual(system, data, xi, 0.9, pi)
    primal = lstd_mu(data, phi, xi, 0.9, policy=lambda s: pi[s], dual=False)
    _close(mean, mean_feature_expectation(pi, primal(states)))


@pytest.mark.parametrize("basis", ["tabular", "rbf"])
@pytest.mark.parametrize("terminals", [False, True])
def test_lspi_dual_matches_primal(problem, basis, terminals) -> None:
    batch, _, garnet = problem
    phi = StateActionFeatures(_psi(basis, garnet), 5)
    data = _with_terminals(batch.transitions) if terminals else batch.transitions
    rewards = torch.randn(len(data), dtype=torch.float64)
    primal = lspi(data, phi, rewards, 0.9, dual=False)
    dual = lspi(data, phi, rewards, 0.9, dual=True)
    assert (dual.iterations, dual.converged) == (primal.iterations, primal.converged)
    _close(dual.w, primal.w)


# ---------------------------------------------------------------- whole fits
def _fit(algo: str, basis: str, kind: str, known: bool, implicit: bool, problem, **kw):
    batch, mdp, garnet = problem
    psi = _psi(basis, garnet)
    if algo == "scirl":
        trainer = SCIRLTrainer(
            features=psi,
            reward_features=kind,  # type: ignore[arg-type]
            implicit=implicit,
            steps=40,
            **kw,
        )
    else:
        trainer = ALGOS[algo](
            features=psi,
            reward_features=kind,  # type: ignore[arg-type]
            implicit=implicit,
            n_iterations=4,
            **kw,
        )
    return trainer, trainer.fit(batch, mdp=mdp if known else None)


@pytest.mark.parametrize("algo", ["proj", "mwal", "mmp", "scirl"])
@pytest.mark.parametrize("known", [True, False])
@pytest.mark.parametrize(
    ("basis", "kind"), [("tabular", "state"), ("rbf", "state"), ("tabular", "state-action")]
)
def test_implicit_fit_matches_dense(problem, algo, known, basis, kind) -> None:
    """The implicit / sample-space path against the dense one, which d <= 3 runs."""
    t_dense, dense = _fit(algo, basis, kind, known, False, problem)
    t_impl, impl = _fit(algo, basis, kind, known, True, problem)
    _close(impl.reward, dense.reward, 1e-8)
    _close(impl.policy, dense.policy, 1e-8)
    if algo == "scirl":
        assert t_impl.classifier_features is None and t_dense.classifier_features is not None
        _close(t_impl.mu_expert, t_dense.mu_expert)
    else:
        assert isinstance(t_impl.last_run, type(t_dense.last_run))
        assert t_impl.last_run is not None and t_dense.last_run is not None
        _close(torch.stack(t_impl.last_run.mus), torch.stack(t_dense.last_run.mus), 1e-8)


@pytest.mark.parametrize("kind", ["state", "state-action"])
def test_scirl_monte_carlo_sparse_table_bit_for_bit(problem, kind) -> None:
    t_dense, dense = _fit("scirl", "tabular", kind, True, False, problem, expert_mu="monte-carlo")
    t_impl, impl = _fit("scirl", "tabular", kind, True, True, problem, expert_mu="monte-carlo")
    assert torch.equal(t_impl.mu_expert, t_dense.mu_expert)
    states = torch.arange(100)
    assert torch.equal(impl.score.mu(states), dense.score.mu(states))
    _close(impl.reward, dense.reward, 1e-8)


# ---------------------------------------------------------------- d = 4 under a memory bound
_D4 = textwrap.dedent(
    """
    import json, resource, sys
    import numpy as np, torch
    torch.set_num_threads(1)
    from lfd_torch.data import sample_mdp, uniform_policy
    from lfd_torch.envs import make_garnet
    from lfd_torch.features import RBFFeatures, TabularFeatures
    from lfd_torch.trainers import Batch
    from lfd_torch.trainers.mmp import MMPTrainer
    from lfd_torch.trainers.mwal import MWALTrainer
    from lfd_torch.trainers.proj import ProjTrainer
    from lfd_torch.trainers.scirl import SCIRLTrainer
    algo, basis, known = sys.argv[1], sys.argv[2], sys.argv[3] == "known"
    g = make_garnet(4, seed=0)
    rng = np.random.default_rng(0)
    d_e = sample_mdp(g.mdp, g.expert_policy, n_trajectories=5, horizon=50, rng=rng)
    d_ne = sample_mdp(g.mdp, uniform_policy(10**4, 5), n_trajectories=200, horizon=5, rng=rng)
    batch = Batch(d_e, d_e + d_ne, 5, g.gamma, 10**4)
    psi = TabularFeatures(10**4) if basis == "tabular" else RBFFeatures(g.coords)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cls = {"proj": ProjTrainer, "mwal": MWALTrainer, "mmp": MMPTrainer}
    if algo == "scirl":
        trainer = SCIRLTrainer(features=psi, steps=10)
    else:
        trainer = cls[algo](features=psi, n_iterations=1)
    result = trainer.fit(batch, mdp=g.mdp if known else None)
    assert result.policy.shape == (10**4, 5) and result.reward.shape == (10**4, 5)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"before_kb": before, "peak_kb": peak}))
    """
)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["mmp", "mwal", "proj", "scirl"])
@pytest.mark.parametrize("known", ["known", "unknown"])
@pytest.mark.parametrize("basis", ["tabular", "rbf"])
def test_d4_fit_stays_under_1_5_gigabytes(algo, known, basis) -> None:
    """A d = 4 fit (one solve or ten SCIRL steps) in a fresh process: its peak RSS stays under
    1.5 GB (the dense tables were 4 GB each; the whole process was killed at 24 GB). About 0.4
    GB is the Garnet itself, 0.4 GB the d = 4 RBF basis tabled at every state."""
    out = subprocess.run(
        [sys.executable, "-c", _D4, algo, basis, known],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    numbers = json.loads(out.stdout.strip().splitlines()[-1])
    assert numbers["peak_kb"] < 1_500_000, numbers
