"""Score functions: ``Q(s, .)`` for a batch of states, ``[N, A]`` (paper, Section IV-C).

A score function is what a score-based imitation learner outputs and, by Theorem 2, the optimal
Q-function of exactly one reward, ``J*Q``. Every score function here is a ``torch.nn.Module`` whose
``forward(states)`` returns ``[N, A]``; :meth:`ScoreFunction.table` evaluates it on every state of a
tabular model, ``[S, A]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from lfd_torch.features import StateFeatures, TabularFeatures, state_index
from lfd_torch.setpolicy import greedy_policy

__all__ = ["ScoreFunction", "LinearScore", "MLPScore", "BoostedScore", "greedy_policy_of_score"]

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
}


class ScoreFunction(nn.Module):
    """Base class: ``forward(states) -> [N, n_actions]``."""

    n_actions: int

    def table(self, n_states: int) -> Tensor:
        """Scores of every state ``0..n_states-1``, ``[S, A]`` (differentiable)."""
        device = next(iter(self.parameters()), torch.empty(0)).device
        return self(torch.arange(n_states, device=device))


class LinearScore(ScoreFunction):
    """``Q(s, a) = theta^T (psi(s) ⊗ e_a)``, stored as a ``[k, A]`` matrix, initialised at 0.

    Zero is the authors' starting point (SPEC section 7: theta_0 = 0).
    """

    def __init__(self, features: StateFeatures, n_actions: int) -> None:
        super().__init__()
        self.features = features
        self.n_actions = int(n_actions)
        dtype = getattr(features, "dtype", torch.float64)
        self.theta = nn.Parameter(torch.zeros(features.dim, self.n_actions, dtype=dtype))

    def forward(self, states: Tensor) -> Tensor:
        if isinstance(self.features, TabularFeatures) and not states.dtype.is_floating_point:
            # one-hot(s) @ theta is row s of theta: an index, not an [N, S] product
            return self.theta[state_index(states, self.features.n_states)]
        psi = self.features(states)
        return psi.to(self.theta.dtype) @ self.theta


class MLPScore(ScoreFunction):
    """A Q-network: ``psi(s)`` (coordinates, one-hot, RBF, ...) -> hidden layers -> ``[A]``.

    Args:
        features: the input module (any :class:`StateFeatures`).
        hidden: hidden layer widths.
        activation: one of relu, tanh, elu, gelu, silu.
        dtype: parameter dtype (float32 is the usual choice for a network).
        generator: a ``torch.Generator`` for the initial weights (same seed, same network).
    """

    def __init__(
        self,
        features: StateFeatures,
        n_actions: int,
        *,
        hidden: Sequence[int] = (64, 64),
        activation: str = "relu",
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        if any(h < 1 for h in hidden):
            raise ValueError(f"hidden widths must be >= 1, got {list(hidden)}")
        self.features = features
        self.n_actions = int(n_actions)
        widths = [features.dim, *hidden, self.n_actions]
        layers: list[nn.Module] = []
        for i, (w_in, w_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            layers.append(nn.Linear(w_in, w_out, dtype=dtype))
            if i < len(widths) - 2:
                layers.append(_ACTIVATIONS[activation]())
        self.net = nn.Sequential(*layers)
        if generator is not None:
            with torch.no_grad():
                for layer in self.net:
                    if isinstance(layer, nn.Linear):
                        bound = layer.in_features**-0.5
                        layer.weight.uniform_(-bound, bound, generator=generator)
                        layer.bias.uniform_(-bound, bound, generator=generator)

    def forward(self, states: Tensor) -> Tensor:
        x = self.features(states)
        return self.net(x.to(self.net[0].weight.dtype))


def greedy_policy_of_score(score: nn.Module, n_states: int) -> Tensor:
    """The policy uniform over the greedy set of ``score`` on every state, float64 ``[S, A]``."""
    with torch.no_grad():
        table = (
            score.table(n_states)
            if isinstance(score, ScoreFunction)
            else score(torch.arange(n_states))
        )
    return greedy_policy(table.to(torch.float64))


class BoostedScore(ScoreFunction):
    """The nonparametric score function of RCAL's boosted form: an additive ensemble of
    regression trees on (state input, one-hot action), ``Q(s, a) = sum_k eta_k h_k(x(s), a)``.

    Trees are scikit-learn regressors fitted by :class:`trainers.rcal.BoostedRCALTrainer`
    (functional subgradient descent); ``n_used`` truncates the ensemble (the best iterate is a
    prefix of it). It has no torch parameters: it is fitted, not optimised by autograd.
    """

    def __init__(self, features: StateFeatures, n_actions: int) -> None:
        super().__init__()
        self.features = features
        self.n_actions = int(n_actions)
        self.trees: list[object] = []
        self.steps: list[float] = []
        self.n_used = 0

    def design(self, states: Tensor) -> Tensor:
        """The trees' input for every action: ``[N * A, dim + A]`` (state input, one-hot a)."""
        x = self.features(states).to(torch.float64)
        n = x.shape[0]
        eye = torch.eye(self.n_actions, dtype=torch.float64, device=x.device)
        rows = torch.cat(
            [x.unsqueeze(1).expand(n, self.n_actions, x.shape[1]), eye.expand(n, -1, -1)], -1
        )
        return rows.reshape(n * self.n_actions, -1)

    def add(self, tree: object, step: float) -> None:
        self.trees = self.trees[: self.n_used] + [tree]
        self.steps = self.steps[: self.n_used] + [float(step)]
        self.n_used = len(self.trees)

    def forward(self, states: Tensor) -> Tensor:
        n = states.shape[0]
        out = torch.zeros(n * self.n_actions, dtype=torch.float64)
        if self.n_used:
            # float32, the dtype scikit-learn trees cast their input to: checks skipped
            x = self.design(states.cpu()).numpy().astype(np.float32)
            for tree, step in zip(
                self.trees[: self.n_used], self.steps[: self.n_used], strict=True
            ):
                pred = tree.predict(x, check_input=False)  # type: ignore[attr-defined]
                out += step * torch.as_tensor(pred)
        return out.reshape(n, self.n_actions).to(states.device)

    def table(self, n_states: int) -> Tensor:
        return self(torch.arange(n_states))
