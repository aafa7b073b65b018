"""Tree: a CART classification tree (scikit-learn) on the state coordinates, label = expert action.

The paper's nonparametric IL baseline. Its score function gives each action the fraction of the
leaf's expert samples that took it, so the greedy set is the leaf's majority vote (ties kept).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only (3.11's typing has them; 3.10 is supported)
    from typing_extensions import Unpack

import numpy as np
import torch
from sklearn.tree import DecisionTreeClassifier
from torch import Tensor, nn

from lfd_torch.features import StateFeatures
from lfd_torch.mdp import TabularMDP
from lfd_torch.scores import ScoreFunction
from lfd_torch.trainers.base import Batch, Trainer, TrainerOptions, as_numpy
from lfd_torch.trees import TensorTree, tree_state

__all__ = ["TreeScore", "TreeTrainer"]


class TreeScore(ScoreFunction):
    """Scores from a fitted classifier over ``features(states)``: ``[N, A]`` leaf frequencies.

    The tree is in the ``state_dict`` as tensors and plain numbers (:mod:`lfd_torch.trees`), so
    ``torch.load(path, weights_only=True)`` reads a saved one: ``TreeScore(None, features,
    n_actions)`` then ``load_state_dict`` restores it, predicting exactly as the fitted one (with
    the pure-torch :class:`~lfd_torch.trees.TensorTree`; a fitted one keeps scikit-learn's).
    """

    def __init__(
        self,
        tree: DecisionTreeClassifier | TensorTree | None,
        features: StateFeatures,
        n_actions: int,
    ):
        super().__init__()
        if isinstance(tree, TensorTree) and tree.classes is None:
            raise ValueError(
                "TreeScore needs a classification tree; this TensorTree is a regressor"
            )
        self.tree = tree
        self.features = features
        self.n_actions = int(n_actions)

    def forward(self, states: Tensor) -> Tensor:
        if self.tree is None:
            raise RuntimeError("TreeScore has no tree: build it with one or load_state_dict one")
        if isinstance(self.tree, TensorTree):  # restored from a state dict: the same bits
            assert self.tree.classes is not None  # set_extra_state takes classifiers only
            x_t = self.features(states.cpu()).detach()
            out_t = torch.zeros((x_t.shape[0], self.n_actions), dtype=torch.float64)
            out_t[:, self.tree.classes.long()] = self.tree.predict_proba(x_t)
            return out_t.to(states.device)
        x = as_numpy(self.features(states.cpu()))
        proba = self.tree.predict_proba(x)
        out = np.zeros((x.shape[0], self.n_actions))
        out[:, self.tree.classes_.astype(int)] = proba
        return torch.as_tensor(out, device=states.device)

    def table(self, n_states: int) -> Tensor:
        return self(torch.arange(n_states))

    def get_extra_state(self) -> dict:
        return {"format": 1, "tree": None if self.tree is None else tree_state(self.tree)}

    def set_extra_state(self, state: dict) -> None:
        if not isinstance(state, dict) or state.get("format") != 1 or "tree" not in state:
            raise ValueError("TreeScore: not a tree score's state (expected format 1 and a tree)")
        if state["tree"] is None:
            self.tree = None
            return
        try:
            tree = TensorTree.from_state(state["tree"])
        except ValueError as err:
            raise ValueError(f"TreeScore: {err}") from None
        if tree.classes is None:
            raise ValueError("TreeScore: the tree is a regressor, not a classifier")
        classes = tree.classes
        if (classes.dtype.is_floating_point and not torch.equal(classes, classes.round())) or bool(
            ((classes < 0) | (classes >= self.n_actions)).any()
        ):
            raise ValueError(
                f"TreeScore: the tree's classes must be actions in [0, {self.n_actions}), "
                f"got {classes.tolist()}"
            )
        width = getattr(self.features, "dim", None)
        if width is not None and tree.n_features != width:
            raise ValueError(
                f"TreeScore: the tree takes {tree.n_features} inputs, the features have {width}"
            )
        self.tree = tree


class TreeTrainer(Trainer):
    """Fits ``DecisionTreeClassifier(random_state=seed, **tree_kwargs)`` on (coords, action).

    Args:
        features: the tree's input, normally :class:`~lfd_torch.features.CoordinateFeatures`.
        tree_kwargs: passed to scikit-learn (e.g. ``max_depth``, ``min_samples_leaf``).
    """

    name = "tree"

    def __init__(
        self,
        *,
        features: StateFeatures,
        tree_kwargs: dict | None = None,
        **kwargs: Unpack[TrainerOptions],
    ) -> None:
        super().__init__(**kwargs)
        self.features = features
        self.tree_kwargs = dict(tree_kwargs or {})

    def build_score(self, batch: Batch, mdp: TabularMDP | None) -> nn.Module:
        x = as_numpy(self.features(batch.expert.states.cpu()))
        y = as_numpy(batch.expert.actions)
        tree = DecisionTreeClassifier(random_state=self.seed, **self.tree_kwargs).fit(x, y)
        return TreeScore(tree, self.features.cpu(), batch.n_actions)
