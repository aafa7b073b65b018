"""Tree: a CART classification tree (scikit-learn) on the state coordinates, label = expert action.

The paper's nonparametric IL baseline. Its score function gives each action the fraction of the
leaf's expert samples that took it, so the greedy set is the leaf's majority vote (ties kept).
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.tree import DecisionTreeClassifier
from torch import Tensor, nn

from lfd_torch.features import StateFeatures
from lfd_torch.mdp import TabularMDP
from lfd_torch.scores import ScoreFunction
from trainers.base import Batch, Trainer, as_numpy

__all__ = ["TreeScore", "TreeTrainer"]


class TreeScore(ScoreFunction):
    """Scores from a fitted classifier over ``features(states)``: ``[N, A]`` leaf frequencies."""

    def __init__(self, tree: DecisionTreeClassifier, features: StateFeatures, n_actions: int):
        super().__init__()
        self.tree = tree
        self.features = features
        self.n_actions = int(n_actions)

    def forward(self, states: Tensor) -> Tensor:
        x = as_numpy(self.features(states.cpu()))
        proba = self.tree.predict_proba(x)
        out = np.zeros((x.shape[0], self.n_actions))
        out[:, self.tree.classes_.astype(int)] = proba
        return torch.as_tensor(out, device=states.device)

    def table(self, n_states: int) -> Tensor:
        return self(torch.arange(n_states))


class TreeTrainer(Trainer):
    """Fits ``DecisionTreeClassifier(random_state=seed, **tree_kwargs)`` on (coords, action).

    Args:
        features: the tree's input, normally :class:`~lfd_torch.features.CoordinateFeatures`.
        tree_kwargs: passed to scikit-learn (e.g. ``max_depth``, ``min_samples_leaf``).
    """

    name = "tree"

    def __init__(
        self, *, features: StateFeatures, tree_kwargs: dict | None = None, **kwargs: object
    ) -> None:
        super().__init__(steps=0, **kwargs)  # type: ignore[arg-type]
        self.features = features
        self.tree_kwargs = dict(tree_kwargs or {})

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module:
        x = as_numpy(self.features(batch.expert.states.cpu()))
        y = as_numpy(batch.expert.actions)
        tree = DecisionTreeClassifier(random_state=self.seed, **self.tree_kwargs).fit(x, y)
        return TreeScore(tree, self.features.cpu(), batch.n_actions)
