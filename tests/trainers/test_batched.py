"""fit_many: the batched loop of many fits gives each fit's own result (to rounding).

The truth is :meth:`Trainer.fit` one problem at a time (the unbatched torch loop, autograd's
subgradients); the written-out subgradients of the batched program are also checked against
autograd on the same objective, at random parameters and at ties (theta = 0).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch.data import Batch, sample_mdp, uniform_policy
from lfd_torch.envs import make_garnet
from lfd_torch.features import TabularFeatures
from lfd_torch.scores import LinearScore
from lfd_torch.trainers import ClassifTrainer, RCALTrainer, SCIRLTrainer
from lfd_torch.trainers.base import Trainer
from lfd_torch.trainers.batched import _Program, batchable, fit_many
from lfd_torch.trainers.constraints import L2Reward, StateOnlyReward

GARNET = make_garnet(2, gamma=0.9, seed=3)


def _batches(horizons=(5, 12, 30), seed=0):
    """Data sets of three sizes on one Garnet: D_E, D_R = D_E + uniform-policy transitions."""
    out = []
    for i, h in enumerate(horizons):
        rng = np.random.default_rng(seed + i)
        d_e = sample_mdp(GARNET.mdp, GARNET.expert_policy, n_trajectories=3, horizon=h, rng=rng)
        uni = uniform_policy(GARNET.n_states, GARNET.n_actions)
        d_ne = sample_mdp(GARNET.mdp, uni, n_trajectories=40, horizon=5, rng=rng)
        out.append(Batch(d_e, d_e + d_ne, GARNET.n_actions, 0.9, GARNET.n_states))
    return out


def _make(algo: str, features, steps: int = 40, lam: float = 0.1):
    if algo == "classif":
        return ClassifTrainer(score=LinearScore(features, GARNET.n_actions), steps=steps)
    if algo == "rcal":
        return RCALTrainer(score=LinearScore(features, GARNET.n_actions), steps=steps, lam=lam)
    if algo == "rcal-priors":  # RCAL with the state-only and L2 priors on top of its L1
        return RCALTrainer(
            score=LinearScore(features, GARNET.n_actions),
            steps=steps,
            lam=lam,
            extra_constraints=[(StateOnlyReward(), 10.0), (L2Reward(), 0.5)],
        )
    return SCIRLTrainer(features=features, steps=steps)


@pytest.fixture(scope="module")
def batches():
    return _batches()


@pytest.mark.parametrize("algo", ["classif", "rcal", "rcal-priors", "scirl"])
@pytest.mark.parametrize("known", [True, False])
def test_fit_many_equals_fit_one_by_one(algo: str, known: bool, batches) -> None:
    features = TabularFeatures(GARNET.n_states)
    mdp = GARNET.mdp if known else None
    # sampled RCAL's r_j = Q(s_j, a_j) - gamma max Q(s'_j) is exactly 0 at many rows, where
    # |r| has a kink: a rounding difference there (the batched sums run in another order) turns
    # a subgradient 0 into +-1 and the normalised steps part ways, so its iterates are compared
    # over the first steps (docs/benchmarks.md says how far its records moved)
    steps = 6 if (algo.startswith("rcal") and not known) else 40
    alone = [_make(algo, features, steps).fit(b, mdp=mdp) for b in batches]
    trainers = [_make(algo, features, steps) for _ in batches]
    assert all(batchable(t) for t in trainers)
    many = fit_many(trainers, batches, mdps=[mdp] * len(batches))
    for a, m in zip(alone, many, strict=True):
        torch.testing.assert_close(m.score.theta, a.score.theta, rtol=0, atol=1e-10)
        assert torch.equal(m.policy, a.policy)
        if a.reward is not None:
            torch.testing.assert_close(m.reward, a.reward, rtol=0, atol=1e-10)
        assert m.metrics["train_accuracy"] == pytest.approx(a.metrics["train_accuracy"])


def test_fit_many_with_an_rbf_basis_equals_fit(batches) -> None:
    from lfd_torch.train import TrainConfig, garnet_problem, make_features

    problem = garnet_problem(GARNET, batches[0].expert, batches[0].expert, 0.9)
    features = make_features(TrainConfig(features="rbf"), problem)
    for algo in ("classif", "rcal"):
        alone = [_make(algo, features).fit(b, mdp=GARNET.mdp) for b in batches]
        many = fit_many(
            [_make(algo, features) for _ in batches], batches, mdps=[GARNET.mdp] * len(batches)
        )
        for a, m in zip(alone, many, strict=True):
            torch.testing.assert_close(m.score.theta, a.score.theta, rtol=0, atol=1e-10)
            assert torch.equal(m.policy, a.policy)


def test_the_written_out_subgradients_are_autograds(batches) -> None:
    """At random parameters and at theta = 0 (ties in every max), with and without the model."""
    features = TabularFeatures(GARNET.n_states)
    for algo in ("classif", "rcal", "rcal-priors", "scirl"):
        for mdp in (GARNET.mdp, None):
            trainers = [_make(algo, features) for _ in batches]
            runs = [t._begin(b, mdp, None) for t, b in zip(trainers, batches, strict=True)]
            program = _Program(trainers, runs)
            gen = torch.Generator().manual_seed(7)
            for theta in (
                torch.randn(program.theta.shape, generator=gen, dtype=torch.float64),
                torch.zeros_like(program.theta),
            ):
                x = theta.clone().requires_grad_(True)
                total = program.objective(x)
                (ref,) = torch.autograd.grad(total.sum(), x)
                value, grad = program.step(theta)
                torch.testing.assert_close(value, total.detach(), rtol=1e-13, atol=1e-13)
                torch.testing.assert_close(grad, ref, rtol=1e-12, atol=1e-13)


def test_trainers_it_cannot_batch_are_fitted_by_their_own_fit(batches) -> None:
    features = TabularFeatures(GARNET.n_states)

    class Custom(ClassifTrainer):  # a user's subclass may change any hook
        def data_loss(self, score, batch, mdp):
            return 2.0 * super().data_loss(score, batch, mdp)

    odd: list[Trainer] = [
        ClassifTrainer(score=LinearScore(features, 5), steps=20, optimizer="adam"),
        Custom(score=LinearScore(features, 5), steps=20),
        ClassifTrainer(score=LinearScore(features, 5), steps=20, patience=5),
    ]
    assert not any(batchable(t) for t in odd)
    alone = [type(t)(**t.options()).fit(b) for t, b in zip(odd, batches, strict=True)]
    many = fit_many(odd, batches)
    for a, m in zip(alone, many, strict=True):
        assert torch.equal(m.score.theta, a.score.theta)


def test_fit_many_refuses_mismatched_inputs(batches) -> None:
    t = ClassifTrainer(score=LinearScore(TabularFeatures(GARNET.n_states), 5), steps=5)
    with pytest.raises(ValueError, match="one batch, mdp and evaluate per trainer"):
        fit_many([t], batches)
    with pytest.raises(ValueError, match="distinct trainer objects"):
        fit_many([t, t], batches[:2])


def test_seconds_count_a_share_of_the_batched_loop(batches) -> None:
    features = TabularFeatures(GARNET.n_states)
    many = fit_many([_make("classif", features) for _ in batches], batches)
    assert all(r.metrics["seconds"] > 0 for r in many)


def _equal_to_fit(make, batches, mdp) -> None:
    alone = [make(i).fit(b, mdp=mdp) for i, b in enumerate(batches)]
    many = fit_many([make(i) for i in range(len(batches))], batches, mdps=[mdp] * len(batches))
    for a, m in zip(alone, many, strict=True):
        torch.testing.assert_close(m.score.theta, a.score.theta, rtol=0, atol=1e-10)
        assert torch.equal(m.policy, a.policy)


def test_fits_over_different_bases_of_one_width_are_not_batched_together(batches) -> None:
    """RBF bases of one width but another sigma: each fit over its own basis."""
    from lfd_torch.features import RBFFeatures

    bases = [RBFFeatures(GARNET.coords, sigma=s) for s in (1.0, 3.0, 1.0)]
    _equal_to_fit(
        lambda i: ClassifTrainer(score=LinearScore(bases[i], GARNET.n_actions), steps=30),
        batches,
        GARNET.mdp,
    )


def test_scirl_fits_of_different_widths_and_with_constraints(batches) -> None:
    """SCIRL over a tabular and an RBF basis in one call (two reward-feature widths), and a
    SCIRL with a constraint (the program has none for SCIRL: its own fit runs)."""
    from lfd_torch.features import RBFFeatures
    from lfd_torch.trainers.constraints import L1Sparsity

    bases = [TabularFeatures(GARNET.n_states), RBFFeatures(GARNET.coords), TabularFeatures(100)]
    _equal_to_fit(lambda i: SCIRLTrainer(features=bases[i], steps=30), batches, GARNET.mdp)
    constrained = SCIRLTrainer(features=bases[0], steps=30, constraints=[(L1Sparsity(), 1.0)])
    assert not batchable(constrained)
    _equal_to_fit(
        lambda i: SCIRLTrainer(features=bases[0], steps=30, constraints=[(L1Sparsity(), 1.0)]),
        batches,
        GARNET.mdp,
    )
