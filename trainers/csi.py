"""CSI: Cascaded Supervised IRL (paper, Section IV-A, Algorithm 2; SPEC section 7).

Step 1 learns a score function Q by any score-based imitation learner (Classif, RCAL linear /
MLP / boosted). Step 2 turns it into a reward: by Theorem 2, ``R = J*Q`` is the unique reward whose
optimal Q-function is Q, so with the model the reward is exact (Eq. 11). Without it, ``J*Q`` is
regressed from D_R: targets ``r_j = Q(s_j, a_j) - gamma max_b Q(s'_j, b)``, plus the authors'
heuristic samples ``((s_i, a), r_min - 1)`` for every expert sample i and non-expert action a,
which tell the regressor that unseen actions are worse. The paper's nonparametric CSI is boosted
RCAL followed by a regression-tree head. Beyond the paper, the ``value`` head
(:func:`value_reward`) takes the state reward ``max_a Q(s, a)`` instead of ``J*Q``: a reward
meant for new dynamics rather than for the source's (docs/reward_priors.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal, get_args

if TYPE_CHECKING:  # annotations only (3.11's typing has them; 3.10 is supported)
    from typing_extensions import Unpack

import torch
from sklearn.tree import DecisionTreeRegressor
from torch import Tensor, nn

from lfd_torch.features import StateActionFeatures, StateFeatures
from lfd_torch.losses import sampled_bellman_residual
from lfd_torch.mdp import TabularMDP, j_star
from lfd_torch.scores import BoostedScore, MLPScore, greedy_policy_of_score
from lfd_torch.trainers.base import Batch, FitResult, Trainer, TrainerOptions, seed_everything

__all__ = [
    "RegressionHead",
    "RidgeHead",
    "TreeHead",
    "MLPHead",
    "CSITrainer",
    "csi_targets",
    "value_reward",
]

HeadName = Literal["exact", "ridge", "tree", "mlp", "value"]


class RegressionHead:
    """Fits ``R(s, a)`` from samples; ``predict(states) -> [N, A]``."""

    def fit(self, states: Tensor, actions: Tensor, targets: Tensor) -> RegressionHead:
        raise NotImplementedError

    def predict(self, states: Tensor) -> Tensor:
        raise NotImplementedError


class RidgeHead(RegressionHead):
    """Least squares on the run's basis ``phi = psi ⊗ e_a`` with ridge ``lam`` (SPEC: 0.1)."""

    def __init__(self, features: StateFeatures, n_actions: int, *, lam: float = 0.1) -> None:
        self.phi, self.lam = StateActionFeatures(features, n_actions), lam

    def fit(self, states: Tensor, actions: Tensor, targets: Tensor) -> RidgeHead:
        f = self.phi(states, actions).to(torch.float64)
        eye = torch.eye(f.shape[1], dtype=torch.float64)
        self.w = torch.linalg.solve(f.T @ f + self.lam * eye, f.T @ targets.to(torch.float64))
        return self

    def predict(self, states: Tensor) -> Tensor:
        return self.phi(states).to(torch.float64) @ self.w


class TreeHead(RegressionHead):
    """A CART regression tree on (state input, one-hot action)."""

    def __init__(self, features: StateFeatures, n_actions: int, *, seed: int = 0, **tree_kwargs):
        self.design = BoostedScore(features, n_actions).design
        self.n_actions = n_actions
        self.tree = DecisionTreeRegressor(random_state=seed, **tree_kwargs)

    def fit(self, states: Tensor, actions: Tensor, targets: Tensor) -> TreeHead:
        rows = self.design(states).reshape(len(states), self.n_actions, -1)
        x = rows[torch.arange(len(states)), actions].numpy()
        self.tree.fit(x, targets.detach().numpy())
        return self

    def predict(self, states: Tensor) -> Tensor:
        out = self.tree.predict(self.design(states).numpy())
        return torch.as_tensor(out).reshape(len(states), self.n_actions)


class MLPHead(RegressionHead):
    """A neural regression head: an MLP over the basis, ``[A]`` outputs, trained by MSE (Adam)."""

    def __init__(
        self,
        features: StateFeatures,
        n_actions: int,
        *,
        hidden: Sequence[int] = (64, 64),
        activation: str = "relu",
        steps: int = 500,
        lr: float = 1e-2,
        seed: int = 0,
    ) -> None:
        self.net = MLPScore(
            features,
            n_actions,
            hidden=hidden,
            activation=activation,
            generator=torch.Generator().manual_seed(seed),
        )
        self.steps, self.lr, self.seed = steps, lr, seed

    def fit(self, states: Tensor, actions: Tensor, targets: Tensor) -> MLPHead:
        seed_everything(self.seed)
        opt = torch.optim.Adam(self.net.parameters(), lr=self.lr)
        y = targets.detach().to(torch.float32)
        for _ in range(self.steps):
            opt.zero_grad()
            pred = self.net(states).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
            nn.functional.mse_loss(pred, y).backward()
            opt.step()
        return self

    def predict(self, states: Tensor) -> Tensor:
        with torch.no_grad():
            return self.net(states).to(torch.float64)


def value_reward(q: Tensor) -> Tensor:
    """The ``value`` head: ``R(s, a) = V_Q(s) = max_b Q(s, b)`` for every ``a``, from a score
    table ``[S, A]``.

    Not ``J*Q``: on the source dynamics its optimal policy is not the greedy policy of ``Q`` in
    general (Theorem 2 no longer applies), but it is a state reward that does not contain a
    shaping by the source kernel, and it is high where the classifier's value is, i.e. along
    the demonstrations. On d=2 Garnets with the model and the state-only prior it transfers to
    new dynamics about as well as SCIRL's reward (docs/reward_priors.md). Needs no model.
    """
    return q.amax(-1, keepdim=True).expand_as(q).clone()


def csi_targets(
    score: nn.Module, batch: Batch, *, heuristic: bool = True
) -> tuple[Tensor, Tensor, Tensor]:
    """The regression set of CSI's step 2: ``(states, actions, targets)``.

    ``r_j = Q(s_j, a_j) - gamma (1 - terminated_j) max_b Q(s'_j, b)`` on D_R, and with
    ``heuristic`` the samples ``((s_i, a), r_min - 1)`` for every expert sample i and every
    ``a != a_i``.
    """
    d_r = batch.transitions
    with torch.no_grad():
        q_sa = score(d_r.states).gather(-1, d_r.actions.unsqueeze(-1)).squeeze(-1)
        r = sampled_bellman_residual(q_sa, score(d_r.next_states), batch.gamma, d_r.terminated).to(
            torch.float64
        )
    states, actions, targets = d_r.states, d_r.actions, r
    if heuristic:
        d_e, n_a = batch.expert, batch.n_actions
        others = torch.arange(n_a, device=d_e.actions.device).expand(len(d_e), n_a)
        mask = others != d_e.actions.unsqueeze(-1)
        # [N_E, A, *state shape]: each expert state once per action (indices or observations)
        extra_s = d_e.states.unsqueeze(1).expand(len(d_e), n_a, *d_e.states.shape[1:])[mask]
        extra_a = others[mask]
        states = torch.cat([states, extra_s])
        actions = torch.cat([actions, extra_a])
        targets = torch.cat(
            [targets, torch.full((len(extra_a),), r.min().item() - 1.0, dtype=torch.float64)]
        )
    return states, actions, targets


class CSITrainer(Trainer):
    """CSI = a score trainer (step 1) + a regression head (step 2).

    Args:
        score_trainer: any trainer returning a score function (Classif, RCAL, boosted RCAL).
        head: ``exact`` (``J*Q`` with the model), ``ridge``, ``tree``, ``mlp``, ``value``
            (:func:`value_reward`, no model needed), or a :class:`RegressionHead` instance.
        features: the head's input basis (ridge: the run's basis; tree: coordinates).
        heuristic: add the authors' non-expert-action samples (on by default).
        step1: a step-1 result already fitted on the same data (e.g. the RCAL run of the same
            sweep unit, SPEC section 8: "CSI reuses that score function"); ``score_trainer`` is
            then not run, and this fit's ``seconds`` do not include step 1 (``step1_seconds``
            in the metrics says what it cost).
        **kwargs: the :class:`~lfd_torch.trainers.base.Trainer` options (seed, device, logger, ...).
    """

    name = "csi"

    def __init__(
        self,
        *,
        score_trainer: Trainer,
        head: HeadName | RegressionHead = "exact",
        features: StateFeatures | None = None,
        heuristic: bool = True,
        head_kwargs: dict | None = None,
        step1: FitResult | None = None,
        **kwargs: Unpack[TrainerOptions],
    ) -> None:
        super().__init__(**kwargs)
        if isinstance(head, str) and head not in get_args(HeadName):
            raise ValueError(f"head must be exact, ridge, tree, mlp or value, got {head!r}")
        if isinstance(head, str) and head not in ("exact", "value") and features is None:
            raise ValueError(f"the {head} head needs features=... (its input basis)")
        self.score_trainer = score_trainer
        self.head = head
        self.features = features
        self.heuristic = heuristic
        self.head_kwargs = dict(head_kwargs or {})
        self.step1 = step1
        if step1 is not None and step1.score is None:
            raise ValueError("step1 must be a fitted result with a score function")

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module | None:
        # step 1: imitation; its score function is frozen for step 2
        step1 = self.step1 if self.step1 is not None else self.score_trainer.fit(batch, mdp=mdp)
        self.step1_metrics = step1.metrics
        return step1.score

    def _step1_report(self) -> dict[str, float]:
        """What this fit reports of step 1: its seconds (``step1_seconds``)."""
        return {f"step1_{k}": v for k, v in self.step1_metrics.items() if k == "seconds"}

    def _make_head(self, n_actions: int) -> RegressionHead:
        if isinstance(self.head, RegressionHead):
            return self.head
        assert self.features is not None
        kinds = {"ridge": RidgeHead, "tree": TreeHead, "mlp": MLPHead}
        kwargs = dict(self.head_kwargs)
        if self.head != "ridge":
            kwargs.setdefault("seed", self.seed)
        return kinds[self.head](self.features, n_actions, **kwargs)

    def finish(self, score: nn.Module | None, batch: Batch, mdp: TabularMDP | None) -> FitResult:
        if score is None:
            raise ValueError("CSI needs a score function from its step 1")
        if batch.n_states is None:
            return self._finish_continuous(score, batch)
        all_states = torch.arange(batch.n_states, device=batch.expert.states.device)
        if self.head == "exact":
            if mdp is None:
                raise ValueError(
                    "the exact head computes R = J*Q with the model: pass mdp (known "
                    "dynamics) or choose a regression head (ridge, tree, mlp)"
                )
            with torch.no_grad():
                reward = j_star(mdp, score(all_states).to(torch.float64))  # Eq. (11)
        elif self.head == "value":
            with torch.no_grad():
                reward = value_reward(score(all_states).to(torch.float64))
        else:
            states, actions, targets = csi_targets(score, batch, heuristic=self.heuristic)
            head = self._make_head(batch.n_actions).fit(states, actions, targets)
            reward = head.predict(all_states)
        if not torch.isfinite(reward).all():
            raise FloatingPointError("CSI's reward is not finite; check the score function")
        return FitResult(
            score=score,
            policy=greedy_policy_of_score(score, batch.n_states),
            reward=reward.detach(),
            policy_suffix="_policy",
            metrics=self._step1_report(),
        )

    def _finish_continuous(self, score: nn.Module, batch: Batch) -> FitResult:
        """Vector observations: no reward table. The ``exact`` head's reward is step 1's
        Q-network read on transitions, ``Q(s, a) - gamma (1 - terminated) max_b Q(s', b)`` (an
        :class:`~lfd_torch.rewards.InverseBellmanReward`: no regression); the ``value`` head's
        its maximum over actions (a :class:`~lfd_torch.rewards.StateValueReward`); the MLP
        head's is the head itself (a :class:`~lfd_torch.rewards.RewardNetwork`); each is
        ``result.reward_model``."""
        from lfd_torch.features import ObservationFeatures
        from lfd_torch.rewards import InverseBellmanReward, RewardNetwork, StateValueReward
        from lfd_torch.scores import MLPScore

        if self.head in ("exact", "value"):
            if not (
                isinstance(score, MLPScore) and isinstance(score.features, ObservationFeatures)
            ):
                raise ValueError(
                    f"the {self.head} head on vector observations reads step 1's Q-network: "
                    "step 1 must be an MLP over ObservationFeatures"
                )
            model = (
                InverseBellmanReward(score, batch.gamma)
                if self.head == "exact"
                else StateValueReward(score)
            )
            return FitResult(
                score=score,
                policy=None,
                reward_model=model,
                policy_suffix="_policy",
                metrics=self._step1_report(),
            )
        if self.head != "mlp" or not isinstance(self.features, ObservationFeatures):
            raise ValueError(
                "CSI on vector observations regresses J*Q with the MLP head over the "
                "observations: head='mlp', features=ObservationFeatures(obs_dim)"
            )
        states, actions, targets = csi_targets(score, batch, heuristic=self.heuristic)
        head = self._make_head(batch.n_actions).fit(states, actions, targets)
        assert isinstance(head, MLPHead)
        with torch.no_grad():
            fitted = head.predict(states).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        return FitResult(
            score=score,
            policy=None,
            reward_model=RewardNetwork(head.net),
            policy_suffix="_policy",
            metrics={
                **self._step1_report(),
                "head_rmse": float((fitted - targets.to(torch.float64)).pow(2).mean().sqrt()),
            },
        )
