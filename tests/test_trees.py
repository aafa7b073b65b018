"""Trees as tensors: the torch predictor is scikit-learn's bit for bit, and tree / boosted score
functions survive ``torch.save(state_dict)`` / ``torch.load(weights_only=True)``."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.tree import DecisionTreeClassifier, DecisionTreeRegressor

from lfd_torch.features import CoordinateFeatures
from lfd_torch.scores import BoostedScore
from lfd_torch.trainers import BoostedRCALTrainer, TreeScore, TreeTrainer
from lfd_torch.trees import TensorTree
from tests.conftest import small_problem


def bits(x: np.ndarray | torch.Tensor) -> np.ndarray:
    """The float64 bit patterns (so -0.0 != 0.0 and NaN == NaN of the same payload)."""
    arr = x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    return np.ascontiguousarray(arr, dtype=np.float64).view(np.int64)


def probe_rows(
    tree: Any, x: np.ndarray, rng: np.random.Generator, dtype: type = np.float32
) -> np.ndarray:
    """Rows of ``x`` with one coordinate moved onto / next to each split's threshold: the
    float32 values around it, or (float64) the threshold and its float64 neighbours, which
    scikit-learn rounds to float32 before comparing (so ``th + ulp`` can go left)."""
    t = tree.tree_
    rows = [x.astype(dtype)]
    for node in np.nonzero(t.children_left != -1)[0]:
        f, th = t.feature[node], t.threshold[node]
        if dtype is np.float64 and not np.isfinite(th):  # NaN-vs-rest split: float32 above
            continue
        at = dtype(th)  # the float32 nearest the (float64) threshold, or the threshold
        for v in (at, np.nextafter(at, dtype(-np.inf)), np.nextafter(at, dtype(np.inf))):
            row = x[rng.integers(len(x))].astype(dtype)
            row[f] = v
            rows.append(row[None])
    return np.concatenate(rows)


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 80),
    d=st.integers(1, 4),
    depth=st.one_of(st.none(), st.integers(1, 8)),
    classifier=st.booleans(),
    discrete=st.booleans(),
    weighted=st.booleans(),
    with_nan=st.booleans(),
)
def test_torch_predictor_is_sklearn_bitwise(
    seed: int,
    n: int,
    d: int,
    depth: int | None,
    classifier: bool,
    discrete: bool,
    weighted: bool,
    with_nan: bool,
) -> None:
    rng = np.random.default_rng(seed)
    # discrete inputs tie a lot (thresholds halfway between few values); continuous ones are
    # float64, which scikit-learn casts to float32 to fit and to predict
    x = rng.integers(-3, 4, size=(n, d)).astype(np.float64) if discrete else rng.normal(size=(n, d))
    if with_nan:  # scikit-learn learns where missing values go (missing_go_to_left)
        x[rng.random(x.shape) < 0.15] = np.nan
    weight = rng.uniform(0.1, 3.0, size=n) if weighted else None
    if classifier:
        labels = np.sort(rng.choice(10, size=rng.integers(1, 5), replace=False))
        y = labels[rng.integers(len(labels), size=n)]
        est = DecisionTreeClassifier(max_depth=depth, random_state=seed % 1000)
    else:
        y = rng.normal(size=n) if not discrete else rng.integers(0, 3, size=n).astype(float)
        est = DecisionTreeRegressor(max_depth=depth, random_state=seed % 1000)
    est.fit(x, y, sample_weight=weight)
    ours = TensorTree.from_sklearn(est)
    assert ours.max_depth == est.get_depth()

    probe = probe_rows(est, np.nan_to_num(x.astype(np.float32)), rng)
    fresh = rng.normal(scale=3.0, size=(50, d)).astype(np.float32)
    for q in (probe, fresh, x.astype(np.float32)):
        q = np.ascontiguousarray(q)
        # NaN (and the infinite thresholds of NaN-vs-rest splits): scikit-learn routes them only
        # when its input checks are skipped
        check = bool(np.isfinite(q).all())
        assert np.array_equal(ours.apply(q).numpy(), est.apply(q, check_input=check))
        if classifier:
            assert np.array_equal(
                bits(ours.predict_proba(torch.from_numpy(q))),
                bits(est.predict_proba(q, check_input=check)),
            )
            assert np.array_equal(ours.predict(q).numpy(), est.predict(q, check_input=check))
        else:
            assert np.array_equal(
                bits(ours.predict(torch.from_numpy(q))), bits(est.predict(q, check_input=check))
            )
    # float64 inputs are cast to float32 first, as scikit-learn does
    q64 = probe_rows(est, np.nan_to_num(x), rng, np.float64)
    want = est.predict_proba(q64) if classifier else est.predict(q64)
    got = ours.predict_proba(q64) if classifier else ours.predict(q64)
    assert np.array_equal(bits(got), bits(want))
    # and the tree's state, through torch.save / torch.load(weights_only=True), is the same tree
    state = TensorTree.from_state(_save_load(ours.state()))
    assert torch.equal(state.apply(probe), ours.apply(probe))


def _save_load(obj: Any, path: Path | None = None) -> Any:
    """``obj`` through ``torch.save`` and ``torch.load(weights_only=True)`` (no pickle)."""
    if path is None:
        buf = io.BytesIO()
        torch.save(obj, buf)
        buf.seek(0)
        return torch.load(buf, weights_only=True)
    torch.save(obj, path)
    return torch.load(path, weights_only=True)


def test_predictor_checks_the_input_width() -> None:
    est = DecisionTreeRegressor(max_depth=2).fit(np.arange(12.0).reshape(6, 2), np.arange(6.0))
    with pytest.raises(ValueError, match=r"\[N, 2\] inputs"):
        TensorTree.from_sklearn(est).predict(torch.zeros(3, 3))


# --------------------------------------------------------------------------- score functions


def fit_boosted(known: bool = True, steps: int = 8) -> tuple[BoostedScore, Any]:
    batch, mdp, g = small_problem()
    trainer = BoostedRCALTrainer(
        features=CoordinateFeatures(g.coords), lam=0.1, steps=steps, max_depth=4, seed=0
    )
    score = trainer.fit(batch, mdp=mdp if known else None).score
    assert isinstance(score, BoostedScore) and score.n_used > 0
    return score, g


def fit_tree() -> tuple[TreeScore, Any]:
    batch, _, g = small_problem()
    score = TreeTrainer(features=CoordinateFeatures(g.coords), seed=0).fit(batch).score
    assert isinstance(score, TreeScore)
    return score, g


def test_tree_score_round_trip(tmp_path: Path) -> None:
    score, g = fit_tree()
    assert isinstance(score.tree, DecisionTreeClassifier)  # fitted: scikit-learn predicts
    state = _save_load(score.state_dict(), tmp_path / "score.pt")
    restored = TreeScore(None, CoordinateFeatures(np.zeros_like(g.coords)), 5)
    restored.load_state_dict(state)
    assert isinstance(restored.tree, TensorTree)
    assert torch.equal(restored.features.coords, score.features.coords)
    assert np.array_equal(bits(restored.table(100)), bits(score.table(100)))
    # off-grid coordinates, including the split points (halfway between grid values)
    rng = np.random.default_rng(0)
    coords = np.concatenate(
        [rng.uniform(-1, 11, size=(200, 2)), rng.integers(-2, 24, size=(200, 2)) / 2]
    )
    states = torch.as_tensor(coords)
    assert np.array_equal(bits(restored(states)), bits(score(states)))
    # a restored module saves the same state again
    again = restored.state_dict()["_extra_state"]["tree"]
    first = state["_extra_state"]["tree"]
    assert all(
        torch.equal(again[k], first[k])
        if isinstance(first[k], torch.Tensor)
        else again[k] == first[k]
        for k in first
    )


def test_tree_score_without_a_tree() -> None:
    empty = TreeScore(None, CoordinateFeatures(np.zeros((3, 2))), 5)
    other = TreeScore(None, CoordinateFeatures(np.zeros((3, 2))), 5)
    other.load_state_dict(_save_load(empty.state_dict()))
    assert other.tree is None
    with pytest.raises(RuntimeError, match="no tree"):
        other.table(3)


@pytest.mark.parametrize("known", [True, False])
def test_boosted_score_round_trip(tmp_path: Path, known: bool) -> None:
    score, g = fit_boosted(known)
    assert all(isinstance(t, DecisionTreeRegressor) for t in score.trees)
    state = _save_load(score.state_dict(), tmp_path / "score.pt")
    restored = BoostedScore(CoordinateFeatures(g.coords), 5)
    restored.load_state_dict(state)
    assert all(isinstance(t, TensorTree) for t in restored.trees)
    assert restored.steps == score.steps and restored.n_used == score.n_used
    assert np.array_equal(bits(restored.table(100)), bits(score.table(100)))
    states = torch.tensor([0, 99, 5, 5, 42])
    assert np.array_equal(bits(restored(states)), bits(score(states)))


def test_boosted_truncation_survives_the_round_trip(tmp_path: Path) -> None:
    score, g = fit_boosted(steps=10)
    n_trees = len(score.trees)
    assert n_trees >= 4
    full = score.table(100)
    score.n_used = 3
    truncated = score.table(100)
    assert not torch.equal(truncated, full)
    state = _save_load(score.state_dict(), tmp_path / "score.pt")
    restored = BoostedScore(CoordinateFeatures(g.coords), 5)
    restored.load_state_dict(state)
    assert restored.n_used == 3 and len(restored.trees) == n_trees  # every tree is kept
    assert np.array_equal(bits(restored.table(100)), bits(truncated))
    restored.n_used = score.n_used = n_trees
    assert np.array_equal(bits(restored.table(100)), bits(full))


def test_boosted_score_without_trees() -> None:
    empty = BoostedScore(CoordinateFeatures(np.zeros((4, 2))), 3)
    restored = BoostedScore(CoordinateFeatures(np.zeros((4, 2))), 3)
    restored.load_state_dict(_save_load(empty.state_dict()))
    assert restored.trees == [] and restored.n_used == 0
    assert torch.equal(restored.table(4), torch.zeros(4, 3, dtype=torch.float64))


# --------------------------------------------------------------------------- malformed states


def _tree(state: dict) -> dict:
    return state["_extra_state"]["tree"]


def _boosted_tree(state: dict) -> dict:
    return state["_extra_state"]["trees"][0]


def _set(key: str, value: Callable[[Any], Any]) -> Callable[[dict], None]:
    def mutate(tree: dict) -> None:
        tree[key] = value(tree[key])

    return mutate


def _set_node(key: str, node: int, value: Any) -> Callable[[dict], None]:
    def mutate(tree: dict) -> None:
        tree[key] = tree[key].clone()
        tree[key][node] = value

    return mutate


TREE_DEFECTS: list[tuple[str, Callable[[dict], None], str]] = [
    ("cycle", _set_node("children_left", 0, 0), r"node 0: children_left must be -1 or a node"),
    ("past the end", _set_node("children_right", 0, 10_000), r"children_right must be -1 or"),
    ("half leaf", _set_node("children_left", 0, -1), r"both be -1 \(a leaf\)"),
    ("feature", _set_node("feature", 0, 7), r"node 0: feature must lie in \[0, 2\)"),
    ("float32 thresholds", _set("threshold", lambda t: t.float()), r"'threshold' must be float64"),
    ("short value", _set("value", lambda v: v[:-1]), r"'value' has \d+ nodes"),
    ("2-D threshold", _set("threshold", lambda t: t[:, None]), r"'threshold' must be 1-D"),
    ("not a tensor", _set("feature", lambda f: f.tolist()), r"'feature' must be a tensor"),
    ("float children", _set("children_left", lambda c: c.double()), r"must be integer"),
    ("bad n_features", _set("n_features", lambda _: 0), r"n_features must be >= 1"),
    ("format", _set("format", lambda _: 99), r"unknown tree state format"),
]


@pytest.mark.parametrize(
    ("what", "mutate", "message"), TREE_DEFECTS, ids=[d[0] for d in TREE_DEFECTS]
)
def test_malformed_tree_arrays_are_refused(
    what: str, mutate: Callable[[dict], None], message: str
) -> None:
    tree_score, g = fit_tree()
    boosted, _ = fit_boosted(steps=3)
    for score, pick, fresh in (
        (tree_score, _tree, TreeScore(None, CoordinateFeatures(g.coords), 5)),
        (boosted, _boosted_tree, BoostedScore(CoordinateFeatures(g.coords), 5)),
    ):
        state = _save_load(score.state_dict())
        if what == "feature" and pick is _boosted_tree:  # the boosted trees see 2 + 5 inputs
            message = message.replace(r"\[0, 2\)", r"\[0, 7\)")
        mutate(pick(state))
        with pytest.raises(ValueError, match=message):
            fresh.load_state_dict(state)
        # nothing was half-loaded
        assert getattr(fresh, "tree", None) is None and getattr(fresh, "trees", []) == []


def test_a_missing_tree_array_is_named() -> None:
    score, g = fit_tree()
    state = _save_load(score.state_dict())
    del _tree(state)["value"]
    with pytest.raises(ValueError, match="lacks value"):
        TreeScore(None, CoordinateFeatures(g.coords), 5).load_state_dict(state)


def test_malformed_boosted_states_are_refused() -> None:
    score, g = fit_boosted(steps=3)

    def load(mutate: Callable[[dict], None]) -> None:
        state = _save_load(score.state_dict())
        mutate(state["_extra_state"])
        BoostedScore(CoordinateFeatures(g.coords), 5).load_state_dict(state)

    with pytest.raises(ValueError, match="one tree a step"):
        load(lambda s: s["trees"].pop())
    with pytest.raises(ValueError, match=r"n_used must be an int in \[0, "):
        load(lambda s: s.update(n_used=len(s["trees"]) + 1))
    with pytest.raises(ValueError, match="steps must be a 1-D float64 tensor"):
        load(lambda s: s.update(steps=s["steps"].tolist()))
    with pytest.raises(ValueError, match=r"tree 0 takes 7 inputs, the design rows have 3 \+ 5"):
        state = _save_load(score.state_dict())
        BoostedScore(CoordinateFeatures(np.zeros((100, 3))), 5).load_state_dict(state)
    with pytest.raises(ValueError, match="tree 1 is a classifier"):
        tree, _ = fit_tree()
        load(lambda s: s["trees"].__setitem__(1, _tree(tree.state_dict())))


def test_malformed_tree_score_states_are_refused() -> None:
    tree, g = fit_tree()
    boosted, _ = fit_boosted(steps=3)
    state = _save_load(tree.state_dict())
    state["_extra_state"]["tree"] = _boosted_tree(boosted.state_dict())
    with pytest.raises(ValueError, match="a regressor, not a classifier"):
        TreeScore(None, CoordinateFeatures(g.coords), 5).load_state_dict(state)
    state = _save_load(tree.state_dict())
    with pytest.raises(ValueError, match=r"classes must be actions in \[0, 3\)"):
        TreeScore(None, CoordinateFeatures(g.coords), 3).load_state_dict(state)
    with pytest.raises(ValueError, match="not a tree score's state"):
        state["_extra_state"] = {"format": 1}
        TreeScore(None, CoordinateFeatures(g.coords), 5).load_state_dict(state)


def test_tree_score_refuses_a_regressor_at_construction() -> None:
    from sklearn.tree import DecisionTreeRegressor

    rng = np.random.default_rng(0)
    x = rng.uniform(size=(20, 2))
    reg = TensorTree.from_sklearn(DecisionTreeRegressor(max_depth=2).fit(x, x[:, 0]))
    with pytest.raises(ValueError, match="needs a classification tree"):
        TreeScore(reg, CoordinateFeatures(x), 5)
