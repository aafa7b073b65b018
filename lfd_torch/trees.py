"""Fitted scikit-learn decision trees as plain tensors, and a pure-torch predictor for them.

A :class:`TensorTree` holds what scikit-learn's ``tree_`` needs to predict (``children_left``,
``children_right``, ``feature``, ``threshold``, ``missing_go_to_left``, ``value``, and the
classes of a classifier) as tensors, so a fitted tree can travel in a ``state_dict`` that
``torch.load(path, weights_only=True)`` reads: :meth:`TensorTree.state` is a dict of tensors and
plain numbers, never a pickled object. Its predictions are scikit-learn's, bit for bit: the input
is cast to float32 (as scikit-learn casts it), a row goes left at a node when
``x[feature] <= threshold`` (the float32 value against the float64 threshold), a NaN goes where
``missing_go_to_left`` says, and a leaf's ``value`` is copied out unchanged (for classifiers it
already holds the class fractions, which ``predict_proba`` returns as they are). Rows are routed
all at once, one level of the tree per step.

The predictor does not repeat scikit-learn's input checks (e.g. its refusal of infinite inputs
when ``check_input=True``); it checks the input's shape.

:class:`RegressionTreeFitter` fits many ``DecisionTreeRegressor(max_depth=..., random_state=seed)``
trees as ``fit(X, y, check_input=False)`` does, without its per-call costs (parameter validation,
a new ``RandomState`` each fit): it calls scikit-learn's tree builder itself, after checking once
per process that this gives scikit-learn's own trees (else it fits them the ordinary way).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["TensorTree", "tree_state", "RegressionTreeFitter", "predict_tree"]

_LEAF = -1  # scikit-learn's TREE_LEAF
_NODE_ARRAYS = ("children_left", "children_right", "feature", "threshold", "missing_go_to_left")
_FORMAT = 1


def _array(arr: np.ndarray, dtype: torch.dtype) -> Tensor:
    """A private contiguous copy of a numpy array (``tree_`` arrays are strided views)."""
    return torch.from_numpy(np.array(arr, copy=True, order="C")).to(dtype)


class TensorTree:
    """A fitted decision tree (regressor or classifier, one output) as tensors on the CPU.

    Args:
        children_left, children_right: ``[n_nodes]`` integer; ``-1`` for both at a leaf, else
            the children's indices, each larger than its parent's (scikit-learn's order).
        feature: ``[n_nodes]`` integer, the split feature of each internal node (ignored at
            leaves, where scikit-learn stores ``-2``).
        threshold: ``[n_nodes]`` float64, go left when ``x[feature] <= threshold``.
        missing_go_to_left: ``[n_nodes]`` bool, where a NaN goes.
        value: ``[n_nodes, K]`` float64: ``K = 1`` for a regressor (the leaf's prediction), the
            class fractions for a classifier.
        n_features: the width of the input.
        classes: ``None`` for a regressor; a classifier's ``classes_``, ``[K]`` (numeric).

    Raises:
        ValueError: when the arrays do not describe such a tree (the message says what is wrong).
    """

    def __init__(
        self,
        *,
        children_left: Tensor,
        children_right: Tensor,
        feature: Tensor,
        threshold: Tensor,
        missing_go_to_left: Tensor,
        value: Tensor,
        n_features: int,
        classes: Tensor | None = None,
    ) -> None:
        arrays = {
            "children_left": children_left,
            "children_right": children_right,
            "feature": feature,
            "threshold": threshold,
            "missing_go_to_left": missing_go_to_left,
            "value": value,
        }
        for name, arr in arrays.items():
            if not isinstance(arr, Tensor):
                raise ValueError(f"tree array {name!r} must be a tensor, got {type(arr).__name__}")
        for name in _NODE_ARRAYS:
            if arrays[name].dim() != 1:
                raise ValueError(
                    f"tree array {name!r} must be 1-D [n_nodes], got shape "
                    f"{tuple(arrays[name].shape)}"
                )
        n = children_left.shape[0]
        if n < 1:
            raise ValueError("a tree needs at least one node, got 0")
        for name in (*_NODE_ARRAYS, "value"):
            if arrays[name].shape[0] != n:
                raise ValueError(
                    f"tree array {name!r} has {arrays[name].shape[0]} nodes, children_left has {n}"
                )
        for name in ("children_left", "children_right", "feature"):
            if arrays[name].dtype.is_floating_point or arrays[name].dtype.is_complex:
                raise ValueError(f"tree array {name!r} must be integer, got {arrays[name].dtype}")
            if arrays[name].dtype == torch.bool:
                raise ValueError(f"tree array {name!r} must be integer, got torch.bool")
        if missing_go_to_left.dtype not in (torch.bool, torch.uint8):
            raise ValueError(
                f"tree array 'missing_go_to_left' must be bool, got {missing_go_to_left.dtype}"
            )
        # float64 exactly: a threshold or value in another dtype would not be scikit-learn's
        for name in ("threshold", "value"):
            if arrays[name].dtype != torch.float64:
                raise ValueError(f"tree array {name!r} must be float64, got {arrays[name].dtype}")
        if value.dim() != 2 or value.shape[1] < 1:
            raise ValueError(
                f"tree array 'value' must be [n_nodes, K >= 1], got {tuple(value.shape)}"
            )
        if isinstance(n_features, bool) or not isinstance(n_features, (int, np.integer)):
            raise ValueError(f"n_features must be an int, got {type(n_features).__name__}")
        if n_features < 1:
            raise ValueError(f"n_features must be >= 1, got {n_features}")

        left = children_left.detach().cpu().long().contiguous()
        right = children_right.detach().cpu().long().contiguous()
        feat = feature.detach().cpu().long().contiguous()
        leaf = left == _LEAF
        if not torch.equal(leaf, right == _LEAF):
            i = int(torch.nonzero(leaf != (right == _LEAF))[0])
            raise ValueError(
                f"node {i}: children_left and children_right must both be -1 (a leaf) or both "
                f"be children, got {int(left[i])} and {int(right[i])}"
            )
        idx = torch.arange(n)
        internal = ~leaf
        for name, child in (("children_left", left), ("children_right", right)):
            bad = internal & ((child <= idx) | (child >= n))
            if bad.any():
                i = int(torch.nonzero(bad)[0])
                raise ValueError(
                    f"node {i}: {name} must be -1 or a node index in ({i}, {n}), "
                    f"got {int(child[i])}"
                )
        children = torch.cat([left[internal], right[internal]])
        if torch.unique(children).numel() != children.numel():
            raise ValueError("a node is the child of two nodes: the arrays are not a tree")
        bad = internal & ((feat < 0) | (feat >= n_features))
        if bad.any():
            i = int(torch.nonzero(bad)[0])
            raise ValueError(f"node {i}: feature must lie in [0, {n_features}), got {int(feat[i])}")
        k = value.shape[1]
        if classes is None:
            if k != 1:
                raise ValueError(f"a regression tree's value must be [n_nodes, 1], got K = {k}")
        else:
            if not isinstance(classes, Tensor) or classes.dim() != 1:
                raise ValueError("classes must be a 1-D tensor")
            if classes.shape[0] != k:
                raise ValueError(f"classes has {classes.shape[0]} entries, value has {k} columns")
            if classes.dtype == torch.bool or classes.dtype.is_complex:
                raise ValueError(f"classes must be integer or float, got {classes.dtype}")

        self.children_left = left
        self.children_right = right
        self.feature = feat
        self.threshold = threshold.detach().cpu().contiguous()
        self.missing_go_to_left = missing_go_to_left.detach().cpu().bool().contiguous()
        self.value = value.detach().cpu().contiguous()
        self.n_features = int(n_features)
        self.classes = None if classes is None else classes.detach().cpu().contiguous()
        # the number of levels to route through (children come after parents, so this ends)
        self.max_depth, level = 0, torch.zeros(1, dtype=torch.long)
        while True:
            level = level[internal[level]]
            if not level.numel():
                break
            level = torch.cat([left[level], right[level]])
            self.max_depth += 1

    @property
    def n_nodes(self) -> int:
        return self.children_left.shape[0]

    @property
    def is_classifier(self) -> bool:
        return self.classes is not None

    @classmethod
    def from_sklearn(cls, estimator: Any) -> TensorTree:
        """The fitted ``DecisionTreeRegressor`` / ``DecisionTreeClassifier`` ``estimator``."""
        t = getattr(estimator, "tree_", None)
        if t is None:
            raise ValueError(f"{type(estimator).__name__} is not a fitted decision tree")
        if t.n_outputs != 1:
            raise ValueError(f"only single-output trees are supported, got {t.n_outputs} outputs")
        classes = getattr(estimator, "classes_", None)
        if classes is not None:
            classes = np.asarray(classes)
            if classes.dtype.kind not in "iuf":
                raise ValueError(
                    f"classes must be numeric to store as a tensor, got {classes.dtype}"
                )
            classes = torch.from_numpy(np.array(classes, copy=True))
        n = t.node_count
        return cls(
            children_left=_array(t.children_left, torch.long),
            children_right=_array(t.children_right, torch.long),
            feature=_array(t.feature, torch.long),
            threshold=_array(t.threshold, torch.float64),
            missing_go_to_left=_array(t.missing_go_to_left, torch.bool),
            value=_array(t.value, torch.float64).reshape(n, -1),
            n_features=int(estimator.n_features_in_),
            classes=classes,
        )

    def state(self) -> dict[str, Any]:
        """Tensors and plain numbers only (``torch.load(..., weights_only=True)`` reads it)."""
        out: dict[str, Any] = {"format": _FORMAT, "n_features": self.n_features}
        for name in (*_NODE_ARRAYS, "value"):
            out[name] = getattr(self, name).clone()
        out["classes"] = None if self.classes is None else self.classes.clone()
        return out

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> TensorTree:
        """The tree :meth:`state` returned; ``ValueError`` says what is wrong with a bad one."""
        if not isinstance(state, Mapping):
            raise ValueError(f"a tree's state must be a dict, got {type(state).__name__}")
        if state.get("format") != _FORMAT:
            raise ValueError(f"unknown tree state format {state.get('format')!r} (expected 1)")
        missing = [k for k in (*_NODE_ARRAYS, "value", "n_features", "classes") if k not in state]
        if missing:
            raise ValueError(f"a tree's state lacks {', '.join(missing)}")
        return cls(
            children_left=state["children_left"],
            children_right=state["children_right"],
            feature=state["feature"],
            threshold=state["threshold"],
            missing_go_to_left=state["missing_go_to_left"],
            value=state["value"],
            n_features=state["n_features"],
            classes=state["classes"],
        )

    def _input(self, x: Tensor | np.ndarray) -> Tensor:
        x = torch.as_tensor(x).detach().cpu()
        if x.dim() != 2 or x.shape[1] != self.n_features:
            raise ValueError(
                f"the tree takes [N, {self.n_features}] inputs, got shape {tuple(x.shape)}"
            )
        return x.to(torch.float32)  # scikit-learn's DTYPE

    def apply(self, x: Tensor | np.ndarray) -> Tensor:
        """The leaf each row of ``x`` (``[N, n_features]``) falls in, ``[N]`` (``tree_.apply``)."""
        x = self._input(x)
        node = torch.zeros(x.shape[0], dtype=torch.long)
        for _ in range(self.max_depth):
            left = self.children_left[node]
            internal = left != _LEAF
            feat = self.feature[node].clamp_min(0)
            # float32 against float64, as scikit-learn compares them (promotion is exact)
            v = x.gather(1, feat.unsqueeze(1)).squeeze(1).to(torch.float64)
            go_left = torch.where(
                torch.isnan(v), self.missing_go_to_left[node], v <= self.threshold[node]
            )
            nxt = torch.where(go_left, left, self.children_right[node])
            node = torch.where(internal, nxt, node)
        return node

    def predict_proba(self, x: Tensor | np.ndarray) -> Tensor:
        """A classifier's ``predict_proba(x)``, ``[N, n_classes]`` float64."""
        if self.classes is None:
            raise ValueError("predict_proba needs a classification tree")
        return self.value[self.apply(x)]

    def predict(self, x: Tensor | np.ndarray) -> Tensor:
        """``predict(x)``: a regressor's ``[N]`` float64 values, a classifier's ``[N]`` classes."""
        values = self.value[self.apply(x)]
        if self.classes is None:
            return values[:, 0]
        return self.classes[values.argmax(1)]  # the first maximum, as numpy's argmax


def tree_state(tree: Any) -> dict[str, Any]:
    """:meth:`TensorTree.state` of a :class:`TensorTree` or a fitted scikit-learn tree."""
    if not isinstance(tree, TensorTree):
        tree = TensorTree.from_sklearn(tree)
    return tree.state()


def predict_tree(tree: Any, x: np.ndarray) -> np.ndarray:
    """A fitted regression tree's predictions on float32 rows ``x``, ``[N]`` float64: what
    ``tree.predict(x, check_input=False)`` returns (the leaves' values), without its checks."""
    t = getattr(tree, "tree_", None)
    if t is not None and getattr(tree, "n_outputs_", None) == 1 and not hasattr(tree, "classes_"):
        return t.predict(x)[:, 0]
    return tree.predict(x, check_input=False)


class RegressionTreeFitter:
    """``DecisionTreeRegressor(max_depth=max_depth, random_state=seed).fit(X, y,
    check_input=False)``, the same tree, fitted many times cheaply.

    ``fit`` runs what scikit-learn's ``fit`` runs once its checks are done (criterion, splitter,
    depth-first builder, on one ``RandomState`` reseeded per tree, as ``random_state=seed``
    seeds a new one) and returns a ``DecisionTreeRegressor`` with the attributes its ``fit``
    sets. Whether that is scikit-learn's tree is checked once per process on a small problem
    with ties (:func:`_builder_matches`); where it is not (another scikit-learn) or ``seed`` is
    None, ``fit`` calls scikit-learn's ``fit`` with parameter validation skipped.

    ``X`` must be what ``check_input=False`` asks: float32, C-contiguous, finite; ``y`` ``[N]``.
    """

    def __init__(self, max_depth: int | None, seed: int | None) -> None:
        self.max_depth, self.seed = max_depth, seed
        self.direct = seed is not None and _builder_matches()
        self._rng = np.random.RandomState(seed) if self.direct else None
        self._rows: tuple[np.ndarray, np.ndarray] | None = None  # (x, its Fortran copy)

    def fit(self, x: np.ndarray, y: np.ndarray) -> Any:
        from sklearn.tree import DecisionTreeRegressor

        est = DecisionTreeRegressor(max_depth=self.max_depth, random_state=self.seed)
        if not self.direct:
            import sklearn

            with sklearn.config_context(skip_parameter_validation=True):
                return est.fit(x, y, check_input=False)
        if self._rows is None or self._rows[0] is not x:
            # the builder reads a feature's column at a time: Fortran order, as scikit-learn
            # casts an input it must copy (the same values, the same tree)
            self._rows = (x, np.asfortranarray(x))
        return _build(est, self._rows[1], y, self._rng, self.seed)


def _build(est: Any, x: np.ndarray, y: np.ndarray, rng: Any, seed: int | None) -> Any:
    """scikit-learn's ``BaseDecisionTree._fit`` for a default regressor (squared error, best
    splitter, depth-first, no pruning, no sample weight) after ``check_input=False``."""
    from sklearn.tree._criterion import MSE
    from sklearn.tree._splitter import BestSplitter
    from sklearn.tree._tree import DepthFirstTreeBuilder, Tree

    n_samples, n_features = x.shape
    y2 = np.reshape(np.atleast_1d(y), (-1, 1))
    if y2.dtype != np.float64 or not y2.flags.contiguous:
        y2 = np.ascontiguousarray(y2, dtype=np.float64)
    if len(y2) != n_samples:
        raise ValueError(f"Number of labels={len(y2)} does not match number of samples={n_samples}")
    rng.seed(seed)  # check_random_state(seed) is a new RandomState(seed): the same draws
    max_depth = np.iinfo(np.int32).max if est.max_depth is None else est.max_depth
    splitter = BestSplitter(MSE(1, n_samples), n_features, 1, 0.0, rng, None)
    tree = Tree(n_features, np.array([1], dtype=np.intp), 1)
    DepthFirstTreeBuilder(splitter, 2, 1, 0.0, max_depth, 0.0).build(tree, x, y2, None, None)
    est.n_features_in_ = est.max_features_ = n_features
    est.n_outputs_, est.tree_ = 1, tree
    return est


_TREE_ARRAYS = (
    *_NODE_ARRAYS,
    "value",
    "impurity",
    "n_node_samples",
    "weighted_n_node_samples",
)


@functools.cache
def _builder_matches() -> bool:
    """Whether :func:`_build` gives scikit-learn's own ``fit`` (tree arrays, attributes) on a
    small problem with tied features and targets, at two depths and two seeds."""
    try:
        from sklearn.tree import DecisionTreeRegressor

        gen = np.random.default_rng(12345)
        x = np.concatenate(
            [gen.integers(0, 4, (120, 2)), np.eye(3)[gen.integers(0, 3, 120)]], axis=1
        ).astype(np.float32)
        y = np.round(gen.standard_normal(120), 1)
        for depth, seed in ((3, 0), (None, 7)):
            ref = DecisionTreeRegressor(max_depth=depth, random_state=seed)
            ref.fit(x, y, check_input=False)
            mine = _build(
                DecisionTreeRegressor(max_depth=depth, random_state=seed),
                x,
                y,
                np.random.RandomState(seed),
                seed,
            )
            if sorted(vars(ref)) != sorted(vars(mine)):
                return False
            if any(
                not np.array_equal(getattr(ref.tree_, k), getattr(mine.tree_, k))
                for k in _TREE_ARRAYS
            ):
                return False
        return True
    except Exception:  # another scikit-learn: its internals differ, use its fit
        return False
