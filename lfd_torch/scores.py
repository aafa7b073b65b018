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
from lfd_torch.trees import TensorTree, predict_tree, tree_state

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
        self.activation = activation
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

    Trees are scikit-learn regressors fitted by :class:`lfd_torch.trainers.rcal.BoostedRCALTrainer`
    (functional subgradient descent); ``n_used`` truncates the ensemble (the best iterate is a
    prefix of it). It has no torch parameters: it is fitted, not optimised by autograd.

    The trees, their steps and ``n_used`` are in the ``state_dict`` as tensors and plain numbers
    (:mod:`lfd_torch.trees`), so ``torch.load(path, weights_only=True)`` reads a saved one; a
    ``BoostedScore(features, n_actions)`` that loads it predicts exactly as the fitted one (with
    the pure-torch :class:`~lfd_torch.trees.TensorTree`; a fitted one keeps scikit-learn's).

    :meth:`forward` evaluates each distinct integer state once, and reads the states of a table
    handed over by :meth:`remember` from it while the ensemble is unchanged (same numbers).
    """

    def __init__(self, features: StateFeatures, n_actions: int) -> None:
        super().__init__()
        self.features = features
        self.n_actions = int(n_actions)
        self.trees: list[object] = []
        self.steps: list[float] = []
        self.n_used = 0
        self._memo: tuple | None = None  # see remember()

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

    def remember(self, states: Tensor, table: Tensor) -> None:
        """Keep ``table`` (``[len(states), A]``), what :meth:`forward` gives on the distinct
        integer ``states`` with the ensemble as it is now: while the ensemble (its trees, steps
        and ``n_used``) stays the same, :meth:`forward` reads those states' rows from it. The
        trainer hands over the table of its points, summed tree by tree as :meth:`forward`
        sums them (a row does not depend on the other rows: the same numbers)."""
        states = states.detach().cpu().long()
        lookup = torch.full((int(states.max()) + 1 if states.numel() else 0,), -1)
        lookup[states] = torch.arange(states.shape[0])
        self._memo = (self._ensemble(), lookup, table.detach().cpu().to(torch.float64))

    def _ensemble(self) -> tuple[int, tuple[object, ...], tuple[float, ...]]:
        k = self.n_used
        return k, tuple(self.trees[:k]), tuple(self.steps[:k])

    def _remembered(self) -> tuple[Tensor, Tensor] | None:
        memo = getattr(self, "_memo", None)
        if memo is None:
            return None
        (k, trees, steps), lookup, table = memo
        now = self._ensemble()
        same = (
            k == now[0]
            and steps == now[2]
            and all(a is b for a, b in zip(trees, now[1], strict=True))
        )
        return (lookup, table) if same else None

    def forward(self, states: Tensor) -> Tensor:
        n = states.shape[0]
        if not self.n_used:
            return torch.zeros(n, self.n_actions, dtype=torch.float64, device=states.device)
        if states.dim() != 1 or states.dtype.is_floating_point or states.dtype == torch.bool:
            return self._predict(states.cpu()).to(states.device)
        # integer states: each distinct state once (a row does not depend on the others), the
        # remembered ones read from the table
        uniq, inverse = torch.unique(states.cpu().long(), return_inverse=True)
        rows = torch.empty(uniq.shape[0], self.n_actions, dtype=torch.float64)
        todo = torch.ones(uniq.shape[0], dtype=torch.bool)
        memo = self._remembered()
        if memo is not None:
            lookup, table = memo
            inside = (uniq >= 0) & (uniq < lookup.shape[0])
            where = torch.full_like(uniq, -1)
            where[inside] = lookup[uniq[inside]]
            todo = where < 0
            rows[~todo] = table[where[~todo]]
        if todo.any():
            rows[todo] = self._predict(uniq[todo])
        return rows[inverse].to(states.device)

    def _predict(self, states: Tensor) -> Tensor:
        """``sum_k eta_k h_k`` on CPU ``states``, ``[N, A]`` float64, tree by tree."""
        n = states.shape[0]
        out = torch.zeros(n * self.n_actions, dtype=torch.float64)
        # float32, the dtype scikit-learn trees cast their input to: checks skipped
        x = self.design(states).numpy().astype(np.float32)
        for tree, step in zip(self.trees[: self.n_used], self.steps[: self.n_used], strict=True):
            if isinstance(tree, TensorTree):  # restored from a state dict: the same bits
                out += step * tree.predict(torch.from_numpy(x))
                continue
            out += step * torch.as_tensor(predict_tree(tree, x))
        return out.reshape(n, self.n_actions)

    def table(self, n_states: int) -> Tensor:
        return self(torch.arange(n_states))

    def get_extra_state(self) -> dict:
        """Every tree (also past ``n_used``), its step and ``n_used``: tensors and numbers only."""
        return {
            "format": 1,
            "n_used": int(self.n_used),
            "steps": torch.tensor(self.steps, dtype=torch.float64),
            "trees": [tree_state(t) for t in self.trees],
        }

    def set_extra_state(self, state: dict) -> None:
        if not isinstance(state, dict) or state.get("format") != 1:
            raise ValueError("BoostedScore: not a boosted score's state (expected format 1)")
        missing = [k for k in ("n_used", "steps", "trees") if k not in state]
        if missing:
            raise ValueError(f"BoostedScore: the state lacks {', '.join(missing)}")
        steps, trees, n_used = state["steps"], state["trees"], state["n_used"]
        if not isinstance(steps, Tensor) or steps.dim() != 1 or steps.dtype != torch.float64:
            raise ValueError("BoostedScore: steps must be a 1-D float64 tensor")
        if not isinstance(trees, list) or len(trees) != len(steps):
            raise ValueError(
                f"BoostedScore: trees must be a list with one tree a step ({len(steps)} steps)"
            )
        if isinstance(n_used, bool) or not isinstance(n_used, int) or not 0 <= n_used <= len(trees):
            raise ValueError(f"BoostedScore: n_used must be an int in [0, {len(trees)}]")
        restored: list[object] = []
        width = getattr(self.features, "dim", None)
        for k, tree in enumerate(trees):
            try:
                t = TensorTree.from_state(tree)
            except ValueError as err:
                raise ValueError(f"BoostedScore: tree {k}: {err}") from None
            if t.is_classifier:
                raise ValueError(f"BoostedScore: tree {k} is a classifier, not a regressor")
            if width is not None and t.n_features != width + self.n_actions:
                raise ValueError(
                    f"BoostedScore: tree {k} takes {t.n_features} inputs, the design rows have "
                    f"{width} + {self.n_actions}"
                )
            restored.append(t)
        self.trees, self.steps, self.n_used = restored, steps.tolist(), n_used
        self._memo = None
