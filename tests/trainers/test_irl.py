"""CSI and SCIRL: Theorem 2 in practice, full-coverage exactness, the regression heads."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfd_torch.data import Transitions, sample_mdp, uniform_policy
from lfd_torch.envs import make_garnet
from lfd_torch.evaluation import normalized_error, normalized_error_of_reward
from lfd_torch.features import CoordinateFeatures, RBFFeatures, TabularFeatures
from lfd_torch.mdp import TabularMDP, j_star
from lfd_torch.scores import LinearScore
from lfd_torch.setpolicy import in_c, support
from lfd_torch.trainers import (
    Batch,
    BoostedRCALTrainer,
    ClassifTrainer,
    CSITrainer,
    RCALTrainer,
    SCIRLTrainer,
)
from lfd_torch.trainers.csi import MLPHead, RidgeHead, TreeHead, csi_targets


def problem(seed: int, horizon: int = 20) -> tuple[Batch, object]:
    g = make_garnet(2, seed=seed)
    rng = np.random.default_rng(seed)
    d_e = sample_mdp(g.mdp, g.expert_policy, n_trajectories=5, horizon=horizon, rng=rng)
    d_ne = sample_mdp(g.mdp, uniform_policy(100, 5), n_trajectories=200, horizon=5, rng=rng)
    return Batch(d_e, d_e + d_ne, 5, 0.9, 100), g


def full_coverage(seed: int = 0) -> tuple[Batch, object]:
    """Ten-step expert trajectories from every state: the expert is shown everywhere."""
    g = make_garnet(2, seed=seed)
    d_e = sample_mdp(
        g.mdp,
        g.expert_policy,
        n_trajectories=100,
        horizon=10,
        rng=seed,
        start_states=np.arange(100),
    )
    return Batch(d_e, d_e, 5, 0.9, 100), g


@pytest.mark.parametrize("basis", ["tabular", "rbf"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_theorem_2_in_practice_t_equals_t_policy(basis: str, seed: int) -> None:
    batch, g = problem(seed)
    psi = TabularFeatures(100) if basis == "tabular" else RBFFeatures(g.coords)
    csi = CSITrainer(score_trainer=RCALTrainer(score=LinearScore(psi, 5), steps=100))
    result = csi.fit(batch, mdp=g.mdp)
    t_reward = normalized_error_of_reward(g.mdp, result.reward).item()
    t_policy = normalized_error(g.mdp, result.policy).item()
    assert t_reward == pytest.approx(t_policy, abs=1e-9)


def test_csi_on_full_coverage_makes_exactly_the_expert_actions_optimal() -> None:
    batch, g = full_coverage()
    step1 = ClassifTrainer(score=LinearScore(TabularFeatures(100), 5), steps=200)
    result = CSITrainer(score_trainer=step1).fit(batch, mdp=g.mdp)
    assert bool(in_c(g.mdp, result.reward, support(g.expert_policy)))


def test_scirl_on_full_coverage_recovers_a_good_reward() -> None:
    batch, g = full_coverage()
    result = SCIRLTrainer(features=TabularFeatures(100), steps=300).fit(batch, mdp=g.mdp)
    t = normalized_error_of_reward(g.mdp, result.reward).item()
    assert t < 0.05
    # state-only by default: the same reward for every action
    assert torch.equal(result.reward, result.reward[:, :1].expand(-1, 5))


def test_scirl_monte_carlo_and_state_action_features_learn() -> None:
    batch, g = problem(0, horizon=50)
    t_uniform = normalized_error(g.mdp, uniform_policy(100, 5)).item()  # 0.78
    for kwargs in ({"expert_mu": "monte-carlo"}, {"reward_features": "state-action"}):
        result = SCIRLTrainer(features=TabularFeatures(100), steps=100, **kwargs).fit(batch)
        t = normalized_error_of_reward(g.mdp, result.reward).item()
        assert t < t_uniform / 2, kwargs  # measured 0.26 (mc) and 0.17 (state-action)
        # a state-only basis gives one reward per state, a state-action basis one per action
        per_action = bool((result.reward != result.reward[:, :1]).any())
        assert per_action is ("reward_features" in kwargs), kwargs


def test_monte_carlo_feature_expectations_by_hand() -> None:
    """Visited (s, a): the mean of its Monte-Carlo sums; the other actions of a visited state:
    gamma times the mean over its visited actions (the heuristic); unvisited states: 0."""
    from types import SimpleNamespace

    from lfd_torch.trainers.scirl import _MonteCarloTable

    d_e = SimpleNamespace(
        states=torch.tensor([0, 0, 1, 3, 3]), actions=torch.tensor([0, 0, 1, 0, 1])
    )
    sums = torch.tensor([[1.0, 0.0], [3.0, 2.0], [5.0, 1.0], [2.0, 2.0], [4.0, 0.0]])
    table = _MonteCarloTable(d_e, sums.double(), n_states=4, n_actions=2, gamma=0.5).table
    expected = torch.tensor(
        [
            [[2.0, 1.0], [1.0, 0.5]],  # (0, 0) seen twice: mean; (0, 1): 0.5 * that
            [[2.5, 0.5], [5.0, 1.0]],  # (1, 1) seen once; (1, 0): 0.5 * it
            [[0.0, 0.0], [0.0, 0.0]],  # state 2 never visited
            [[2.0, 2.0], [4.0, 0.0]],  # both actions of state 3 seen: their own sums
        ],
        dtype=torch.float64,
    )
    torch.testing.assert_close(table, expected, rtol=0, atol=0)


def deterministic_mdp(seed: int = 0) -> TabularMDP:
    """B = 1: the sampled target Q(s,a) - gamma max Q(s') is exactly J*Q(s, a)."""
    g = make_garnet(2, seed=seed, branching=1)
    return g.mdp, g.coords


def covering_data(mdp: TabularMDP, repeats: int) -> Transitions:
    s = np.repeat(np.arange(100), 5 * repeats)
    a = np.tile(np.repeat(np.arange(5), repeats), 100)
    nxt = mdp.next_states.numpy()[s, a, 0]
    return Transitions.from_numpy(
        states=s,
        actions=a,
        next_states=nxt,
        trajectory_ids=np.arange(len(s)),
        steps=np.zeros_like(s),
    )


def test_ridge_head_reproduces_j_star_up_to_the_ridge_bias(rng: np.random.Generator) -> None:
    mdp, _ = deterministic_mdp()
    q = torch.as_tensor(rng.normal(size=(100, 5)))
    score = LinearScore(TabularFeatures(100), 5)
    with torch.no_grad():
        score.theta.copy_(q)
    d = covering_data(mdp, repeats=3)
    batch = Batch(d, d, 5, 0.9, 100)
    states, actions, targets = csi_targets(score, batch, heuristic=False)
    head = RidgeHead(TabularFeatures(100), 5, lam=0.1).fit(states, actions, targets)
    # one-hot features: each weight is sum(r) / (n + lambda) with n = 3 identical targets
    expected = j_star(mdp, q) * 3 / (3 + 0.1)
    torch.testing.assert_close(head.predict(torch.arange(100)), expected, rtol=0, atol=1e-10)


def test_tree_and_mlp_heads_fit_their_targets(rng: np.random.Generator) -> None:
    mdp, coords = deterministic_mdp()
    q = torch.as_tensor(rng.normal(size=(100, 5)))
    target = j_star(mdp, q)
    d = covering_data(mdp, repeats=1)
    tree = TreeHead(CoordinateFeatures(coords), 5).fit(
        d.states, d.actions, target[d.states, d.actions]
    )
    torch.testing.assert_close(tree.predict(torch.arange(100)), target, rtol=0, atol=1e-12)
    # the MLP reads one-hot states: it can fit 500 arbitrary targets, which a fit must then do
    mlp = MLPHead(TabularFeatures(100), 5, hidden=(64,), steps=400, lr=1e-2)
    mlp.fit(d.states, d.actions, target[d.states, d.actions])
    residual = ((mlp.predict(torch.arange(100)) - target) ** 2).mean() / target.var()
    assert residual < 0.01


def test_csi_heuristic_adds_worse_samples_for_unseen_actions() -> None:
    batch, _ = problem(0)
    score = RCALTrainer(score=LinearScore(TabularFeatures(100), 5), steps=50).fit(batch).score
    s0, a0, r0 = csi_targets(score, batch, heuristic=False)
    s1, a1, r1 = csi_targets(score, batch, heuristic=True)
    n_extra = len(batch.expert) * 4
    assert len(r1) == len(r0) + n_extra
    expected = torch.full((n_extra,), r0.min().item() - 1.0, dtype=torch.float64)
    assert torch.equal(r1[len(r0) :], expected)
    assert torch.equal(s1[: len(s0)], s0) and torch.equal(a1[: len(a0)], a0)


def test_nonparametric_csi_runs_without_the_model() -> None:
    batch, g = problem(1, horizon=50)
    csi = CSITrainer(
        score_trainer=BoostedRCALTrainer(features=CoordinateFeatures(g.coords), steps=50),
        head="tree",
        features=CoordinateFeatures(g.coords),
    )
    result = csi.fit(batch)
    t = normalized_error_of_reward(g.mdp, result.reward).item()
    t_uniform = normalized_error(g.mdp, uniform_policy(100, 5)).item()
    assert t < t_uniform


def test_exact_head_without_the_model_is_a_clear_error() -> None:
    batch, _ = problem(0)
    csi = CSITrainer(
        score_trainer=ClassifTrainer(score=LinearScore(TabularFeatures(100), 5), steps=5)
    )
    with pytest.raises(ValueError, match="exact head computes R = J\\*Q with the model"):
        csi.fit(batch)


def test_boosted_rcal_lowers_its_criterion() -> None:
    batch, g = problem(0)
    trainer = BoostedRCALTrainer(features=CoordinateFeatures(g.coords), steps=60, log_every=1)
    result = trainer.fit(batch, mdp=g.mdp)
    assert result.metrics["train_accuracy"] == 1.0
    # the second method: the same boosting with lam = 0 stops after the Classif phase, the
    # point the constrained phase starts from; that phase must lower the lam = 0.1 criterion
    # and the L1 norm of the implied reward it penalises (the zero score function, criterion
    # 1.0, is beaten by the Classif phase alone)
    classif = BoostedRCALTrainer(
        features=CoordinateFeatures(g.coords), steps=60, lam=0.0, log_every=1
    ).fit(batch, mdp=g.mdp)
    with torch.no_grad():
        rcal_obj = trainer.objective(result.score, batch, g.mdp)[0].item()
        classif_obj = trainer.objective(classif.score, batch, g.mdp)[0].item()
        assert rcal_obj < classif_obj < 1.0
        table = result.score.table(100)
        mean_abs = j_star(g.mdp, classif.score.table(100)).abs().mean()
        assert j_star(g.mdp, table).abs().mean() < mean_abs
