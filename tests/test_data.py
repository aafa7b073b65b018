"""Tests of lfd_torch.data: sampling against exact probabilities, validation, files."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_torch.data import (
    ALL_FIELDS,
    FIELDS,
    DataError,
    Transitions,
    _inverse_cdf_table,
    _pick,
    sample_env,
    sample_mdp,
    uniform_policy,
)
from lfd_torch.mdp import TabularMDP


# --------------------------------------------------------------------------- fixtures
def tiny_mdp() -> TabularMDP:
    """3 states, 2 actions, 4 slots. State 2 sits only in zero-probability slots (first, middle,
    last): it is never a successor, so any draw of a zero-probability slot shows up as s' = 2."""
    ns = np.tile(np.array([[2, 0, 1, 2], [0, 2, 1, 2]]), (3, 1, 1))
    probs = np.tile(np.array([[0.0, 0.3, 0.7, 0.0], [0.4, 0.0, 0.6, 0.0]]), (3, 1, 1))
    return TabularMDP(ns, probs, np.zeros((3, 2)), 0.9)


def chain_mdp() -> TabularMDP:
    """2-state chain, the same dynamics for both actions: P(0->0)=0.3, P(1->0)=0.6."""
    ns = np.tile(np.array([0, 1]), (2, 2, 1))
    probs = np.array([[[0.3, 0.7]] * 2, [[0.6, 0.4]] * 2])
    return TabularMDP(ns, probs, np.zeros((2, 2)), 0.9)


def hand_transitions(**overrides: Any) -> dict[str, Any]:
    arrays: dict[str, Any] = dict(
        states=np.array([0, 1, 2, 1, 0]),
        actions=np.array([3, 1, 0, 4, 2]),
        next_states=np.array([1, 2, 1, 0, 0]),
        trajectory_ids=np.array([1, 0, 0, 1, 0]),
        steps=np.array([0, 1, 0, 1, 2]),
    )
    arrays.update(overrides)
    return arrays


def float_transitions(n: int = 6, dim: int = 3, dtype: Any = np.float32) -> Transitions:
    rng = np.random.default_rng(0)
    return Transitions.from_numpy(
        states=rng.normal(size=(n, dim)).astype(dtype),
        actions=rng.integers(0, 2, size=n),
        next_states=rng.normal(size=(n, dim)).astype(dtype),
        trajectory_ids=np.repeat([0, 1], n // 2),
        steps=np.tile(np.arange(n // 2), 2),
    )


def assert_same(a: Transitions, b: Transitions) -> None:
    for name in ALL_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        assert torch.equal(x, y), name


# --------------------------------------------------------------------------- sample_mdp
def test_successors_always_have_positive_probability() -> None:
    mdp = tiny_mdp()
    data = sample_mdp(mdp, uniform_policy(3, 2), n_trajectories=100, horizon=20, rng=0)
    assert len(data) == 2000
    p = mdp.dense_transitions()
    assert bool((p[data.states, data.actions, data.next_states] > 0).all())
    assert not bool((data.next_states == 2).any())


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_never_draws_zero_probability_slot_or_action(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_s, n_a = int(rng.integers(2, 6)), int(rng.integers(1, 4))
    b = int(rng.integers(1, n_s + 1))
    # Distinct successors per row, so a positive dense probability means a positive slot.
    ns = np.stack([rng.permutation(n_s)[:b] for _ in range(n_s * n_a)]).reshape(n_s, n_a, b)
    weights = rng.random((n_s, n_a, b)) * (rng.random((n_s, n_a, b)) < 0.6)
    weights[..., rng.integers(b)] += 0.1  # at least one positive slot per row
    probs = weights / weights.sum(-1, keepdims=True)
    pi = rng.random((n_s, n_a)) * (rng.random((n_s, n_a)) < 0.6)
    pi[:, rng.integers(n_a)] += 0.1
    pi /= pi.sum(-1, keepdims=True)
    mdp = TabularMDP(ns, probs, np.zeros((n_s, n_a)), 0.5)
    data = sample_mdp(mdp, pi, n_trajectories=20, horizon=10, rng=rng)
    p = mdp.dense_transitions()
    assert bool((p[data.states, data.actions, data.next_states] > 0).all())
    assert bool((torch.as_tensor(pi)[data.states, data.actions] > 0).all())


def test_pick_guards_cumsum_round_off() -> None:
    # cumsum([0.1] * 10) = 0.9999999999999999 = nextafter(1, 0): a uniform draw that high would
    # fall past the last positive slot onto the padding slot without the +inf guard.
    cdf = _inverse_cdf_table(np.array([[0.1] * 10 + [0.0, 0.0]]))
    assert _pick(cdf, np.array([np.nextafter(1.0, 0.0)]))[0] == 9
    cdf = _inverse_cdf_table(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_array_equal(_pick(cdf, np.array([0.0, 0.0])), [1, 2])


def test_empirical_frequencies_match_probabilities() -> None:
    mdp = chain_mdp()
    pi = np.array([[0.25, 0.75], [0.25, 0.75]])
    data = sample_mdp(mdp, pi, n_trajectories=200, horizon=50, rng=123)
    s, a, s2 = data.states.numpy(), data.actions.numpy(), data.next_states.numpy()
    # Each frequency is a mean of n Bernoulli(p) draws: std sqrt(p (1 - p) / n). Five std gives
    # a false-failure chance below 1e-6 (and the seed is fixed), while a wrong sampler (say a
    # swapped row, off by >= 0.3) misses by far more than 5 std = 0.03 at n ~ 4000.
    checks = [
        (a == 1, 0.75),
        (s2[s == 0] == 0, 0.3),
        (s2[s == 1] == 0, 0.6),
    ]
    for hits, p in checks:
        n = hits.size
        assert n > 3000
        assert abs(hits.mean() - p) < 5 * math.sqrt(p * (1 - p) / n)


def test_same_seed_same_data_different_seed_different_data() -> None:
    mdp, pi = tiny_mdp(), uniform_policy(3, 2)
    a = sample_mdp(mdp, pi, n_trajectories=10, horizon=15, rng=7)
    b = sample_mdp(mdp, pi, n_trajectories=10, horizon=15, rng=np.random.default_rng(7))
    c = sample_mdp(mdp, pi, n_trajectories=10, horizon=15, rng=8)
    assert_same(a, b)
    assert not torch.equal(a.actions, c.actions)


def test_documented_draw_order_and_layout() -> None:
    mdp = tiny_mdp()
    data = sample_mdp(mdp, uniform_policy(3, 2), n_trajectories=6, horizon=4, rng=11)
    starts = np.random.default_rng(11).integers(0, 3, size=6)  # the first draw: s_0 ~ rho
    np.testing.assert_array_equal(data.states[data.steps == 0].numpy(), starts)
    np.testing.assert_array_equal(data.trajectory_ids.numpy(), np.repeat(np.arange(6), 4))
    np.testing.assert_array_equal(data.steps.numpy(), np.tile(np.arange(4), 6))
    # Rows follow each trajectory: s' of step t is s of step t + 1.
    nxt = data.next_states.reshape(6, 4)[:, :-1]
    assert torch.equal(nxt, data.states.reshape(6, 4)[:, 1:])


def test_start_states_and_rejections() -> None:
    mdp = tiny_mdp()
    data = sample_mdp(mdp, uniform_policy(3, 2), n_trajectories=5, horizon=3, rng=0, start_states=1)
    assert bool((data.states[data.steps == 0] == 1).all())
    with pytest.raises(ValueError, match="unbatched"):
        sample_mdp(
            TabularMDP.stack([mdp, mdp]), uniform_policy(3, 2), n_trajectories=1, horizon=1, rng=0
        )
    with pytest.raises(ValueError, match="sum to 1"):
        sample_mdp(mdp, np.full((3, 2), 0.4), n_trajectories=1, horizon=1, rng=0)
    with pytest.raises(ValueError, match=r"\[S, A\] = \[3, 2\]"):
        sample_mdp(mdp, uniform_policy(2, 2), n_trajectories=1, horizon=1, rng=0)
    with pytest.raises(ValueError, match="horizon >= 1"):
        sample_mdp(mdp, uniform_policy(3, 2), n_trajectories=1, horizon=0, rng=0)
    with pytest.raises(TypeError, match="Generator or an int seed"):
        sample_mdp(mdp, uniform_policy(3, 2), n_trajectories=1, horizon=1, rng=None)  # type: ignore[arg-type]


def test_uniform_policy() -> None:
    pi = uniform_policy(4, 5)
    assert pi.shape == (4, 5) and pi.dtype == torch.float64
    torch.testing.assert_close(pi.sum(-1), torch.ones(4, dtype=torch.float64))


# --------------------------------------------------------------------------- files
@pytest.mark.parametrize("kind", ["int", "float32", "float64"])
def test_save_load_round_trip(tmp_path: Path, kind: str) -> None:
    if kind == "int":
        data = sample_mdp(tiny_mdp(), uniform_policy(3, 2), n_trajectories=4, horizon=5, rng=1)
    else:
        data = float_transitions(dtype=np.dtype(kind))
    path = tmp_path / "d.npz"
    data.save(path)
    data.save(path)  # overwriting is fine
    assert_same(Transitions.load(path), data)
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]  # no temporary file left behind
    assert set(np.load(path).files) == set(ALL_FIELDS)


class _Payload:
    """Unpickling this calls _pwned, which would leave a marker file: proof that code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (_pwned, (str(self.marker),))


def _pwned(marker: str) -> None:
    Path(marker).write_text("unpickled")


def test_object_array_file_is_rejected_and_never_unpickled(tmp_path: Path) -> None:
    marker, path = tmp_path / "marker", tmp_path / "evil.npz"
    arrays = hand_transitions(states=np.array([_Payload(marker)] * 5, dtype=object))
    np.savez(path, **arrays)  # allow_pickle defaults to True when writing
    with pytest.raises(DataError, match="object array.*never loaded"):
        Transitions.load(path)
    assert not marker.exists()
    # The file really is dangerous: numpy with allow_pickle=True would have run the payload.
    np.load(path, allow_pickle=True)["states"]
    assert marker.exists()


def test_file_errors(tmp_path: Path) -> None:
    text = tmp_path / "notes.npz"
    text.write_text("states,actions\n0,1\n")
    with pytest.raises(DataError, match="not an .npz archive"):
        Transitions.load(text)
    with pytest.raises(DataError, match="no such file"):
        Transitions.load(tmp_path / "missing.npz")
    partial = tmp_path / "partial.npz"
    np.savez(partial, **{k: v for k, v in hand_transitions().items() if k != "steps"})
    with pytest.raises(DataError, match=r"lacks the arrays \[.steps.\].*needs"):
        Transitions.load(partial)
    good = tmp_path / "good.npz"
    Transitions.from_numpy(**hand_transitions()).save(good)
    damaged = tmp_path / "damaged.npz"
    damaged.write_bytes(good.read_bytes()[:-40])  # cut the zip's central directory
    with pytest.raises(DataError, match="not an .npz archive"):
        Transitions.load(damaged)
    scrambled = bytearray(good.read_bytes())
    scrambled[60:90] = bytes(30)  # inside the first member's compressed data
    damaged.write_bytes(bytes(scrambled))
    with pytest.raises(DataError, match="cannot read.*damaged"):
        Transitions.load(damaged)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **hand_transitions(actions=np.array([0.0, 1, 1, 0, 1])))
    with pytest.raises(DataError, match="bad.npz.*actions must be int64"):
        Transitions.load(bad)


# --------------------------------------------------------------------------- validate
@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"actions": np.array([0, 1])}, r"different lengths \(states=5, actions=2"),
        ({k: np.zeros(0, dtype=np.int64) for k in FIELDS}, "empty"),
        ({"actions": np.array([0, 1, -1, 0, 1])}, r"actions must be indices in \[0, n_actions\)"),
        ({"states": np.array([0, 1, -2, 1, 0])}, r"states must be indices in \[0, n_states\)"),
        ({"actions": np.array([0, 1.0, 1, 0, 1])}, "actions must be int64.*convert with .long"),
        ({"actions": np.array([True, False, True, True, False])}, "actions must be int64"),
        (
            {"states": np.array([True] * 5), "next_states": np.array([False] * 5)},
            "states must be int64 indices or float observations",
        ),
        ({"states": np.array(list("abcde"))}, "neither integer nor float"),
        ({"states": np.array([0, "x", None, 1, 2], dtype=object)}, "object array"),
        ({"next_states": np.zeros(5)}, "same kind of state"),
        ({"states": np.zeros((5, 2)), "next_states": np.zeros((5, 3))}, "different shapes"),
        (
            {"states": np.zeros((5, 2), dtype=np.int64), "next_states": np.zeros((5, 2), np.int64)},
            "integer states must be 1-D",
        ),
        ({"actions": np.zeros((5, 1), dtype=np.int64)}, r"actions must be 1-D.*reshape\(-1\)"),
        ({"steps": np.array([0, 1, -1, 1, 2])}, "steps must be >= 0"),
        ({"steps": np.array([0, 1, 1, 1, 2])}, r"\(trajectory_id, step\) pair occurs twice"),
        (
            {"states": np.array([[0.0], [np.nan], [1], [2], [3]]), "next_states": np.ones((5, 1))},
            "states contains NaN or inf",
        ),
        (
            {"states": np.ones((5, 1)), "next_states": np.array([[0.0], [np.inf], [1], [2], [3]])},
            "next_states contains NaN or inf",
        ),
    ],
)
def test_validate_rejections(overrides: dict[str, Any], match: str) -> None:
    with pytest.raises(DataError, match=match):
        Transitions.from_numpy(**hand_transitions(**overrides))


def test_validate_ranges_and_types() -> None:
    data = Transitions.from_numpy(**hand_transitions())
    assert data.validate(n_states=3, n_actions=5) is data
    with pytest.raises(DataError, match=r"actions must be indices in \[0, 4\), found .*\[0, 4\]"):
        data.validate(n_actions=4)
    with pytest.raises(DataError, match=r"states must be indices in \[0, 2\).*collected on"):
        data.validate(n_states=2)
    with pytest.raises(DataError, match="float observations.*pass n_states only"):
        float_transitions().validate(n_states=3)
    raw = hand_transitions()
    with pytest.raises(DataError, match="not a torch.Tensor.*from_numpy"):
        Transitions(**raw).validate()
    as_int32 = {k: torch.as_tensor(v, dtype=torch.int32) for k, v in raw.items()}
    with pytest.raises(DataError, match="int64"):
        Transitions(**as_int32).validate()


# --------------------------------------------------------------------------- trajectories
def test_next_actions_and_starts_on_hand_example() -> None:
    # Trajectory 0: rows 2, 1, 4 (steps 0, 1, 2); trajectory 1: rows 0, 3; stored shuffled.
    data = Transitions.from_numpy(**hand_transitions())
    nxt = data.next_actions()
    assert nxt.actions.tolist() == [4, 2, 1, 0, 0]
    assert nxt.valid.tolist() == [True, True, True, False, False]
    assert data.trajectory_starts().tolist() == [True, False, True, False, False]
    # A gap (trajectory 0 keeps steps 0, 2, 3) leaves step 0 no next action, not a wrong one.
    gap = Transitions.from_numpy(**hand_transitions(steps=np.array([0, 2, 0, 1, 3])))
    assert gap.next_actions().valid.tolist() == [True, True, False, False, False]
    assert gap.trajectory_starts().tolist() == [True, False, True, False, False]


def test_concat_keeps_trajectory_ids_distinct() -> None:
    mdp = tiny_mdp()
    d_e = sample_mdp(mdp, uniform_policy(3, 2), n_trajectories=5, horizon=4, rng=0)
    d_ne = sample_mdp(mdp, uniform_policy(3, 2), n_trajectories=20, horizon=3, rng=1)
    d_r = d_e + d_ne
    assert len(d_r) == len(d_e) + len(d_ne)
    assert d_r.n_trajectories == 25
    assert torch.equal(d_r.trajectory_ids[: len(d_e)], d_e.trajectory_ids)
    assert int(d_r.trajectory_ids[len(d_e) :].min()) == 5
    assert int(d_r.trajectory_starts().sum()) == 25
    assert int(d_r.next_actions().valid.sum()) == 5 * 3 + 20 * 2
    assert_same(d_e.concat([d_ne]), d_r)
    assert d_e.concat(d_ne, d_ne).n_trajectories == 45
    with pytest.raises(DataError, match="cannot concatenate"):
        d_e + float_transitions()


def test_to_and_repr() -> None:
    data = Transitions.from_numpy(**hand_transitions())
    assert_same(data.to("cpu"), data)
    assert "n=5" in repr(data) and "trajectories=2" in repr(data)
    assert set(data.as_numpy()) == set(ALL_FIELDS)


# --------------------------------------------------------------------------- sample_env
FROZEN_TERMINAL = {5, 7, 11, 12, 15}  # holes and goal of the 4x4 FrozenLake map


def random_action(obs: Any, rng: np.random.Generator) -> int:
    return int(rng.integers(4))


def test_sample_env_frozen_lake() -> None:
    env = gymnasium.make("FrozenLake-v1", is_slippery=False)
    data = sample_env(env, random_action, n_trajectories=30, horizon=12, rng=3)
    data.validate(n_states=16, n_actions=4)
    assert data.is_tabular and data.n_trajectories == 30
    nxt = data.next_actions()
    # Inside a trajectory, s' of a transition is s of the next one; no state but the last
    # transition's s' is terminal, and a trajectory shorter than the horizon ended at one.
    for tid in range(30):
        rows = data.trajectory_ids == tid
        s, s2 = data.states[rows], data.next_states[rows]
        assert torch.equal(s2[:-1], s[1:])
        assert not set(s.tolist()) & FROZEN_TERMINAL
        assert int(rows.sum()) == 12 or int(s2[-1]) in FROZEN_TERMINAL
        assert nxt.valid[rows].tolist() == [True] * (int(rows.sum()) - 1) + [False]
    again = sample_env(env, random_action, n_trajectories=30, horizon=12, rng=3)
    assert_same(data, again)


class LineWorld(gymnasium.Env[np.ndarray, int]):
    """A float position on a line; action 1 moves right, 0 left; reaching 3 terminates."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = gymnasium.spaces.Box(-10.0, 10.0, shape=(1,), dtype=np.float32)
        self.action_space = gymnasium.spaces.Discrete(2)
        self.x = 0.0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(0.0, 1.0))
        return np.array([self.x], dtype=np.float32), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.x += 1.0 if action == 1 else -1.0
        return np.array([self.x], dtype=np.float32), 0.0, self.x >= 3.0, False, {}


def test_sample_env_box_observations_and_truncation(tmp_path: Path) -> None:
    env = gymnasium.wrappers.TimeLimit(LineWorld(), max_episode_steps=4)
    data = sample_env(env, lambda obs, rng: 1, n_trajectories=3, horizon=10, rng=0)
    assert data.states.dtype == torch.float32 and data.states.shape == (9, 1)
    assert data.steps.tolist() == [0, 1, 2] * 3  # terminated at x >= 3 after three steps
    left = sample_env(env, lambda obs, rng: 0, n_trajectories=2, horizon=10, rng=0)
    assert left.steps.tolist() == [0, 1, 2, 3] * 2  # truncated by the time limit
    assert not torch.equal(left.states[0], left.states[4])  # reset seeds differ per trajectory
    path = tmp_path / "line.npz"
    data.save(path)
    assert_same(Transitions.load(path), data)
    with pytest.raises(ValueError, match=r"returned 7, not in Discrete\(2\)"):
        sample_env(env, lambda obs, rng: 7, n_trajectories=1, horizon=2, rng=0)
    boxed = gymnasium.make("MountainCarContinuous-v0")
    with pytest.raises(ValueError, match="Discrete action space"):
        sample_env(boxed, random_action, n_trajectories=1, horizon=1, rng=0)


class _ShiftedChain(gymnasium.Env):
    """Observations Discrete(3, start=10), actions Discrete(2, start=-1): action -1 stays,
    action 0 moves one state up (wrapping), from observation 10 at reset."""

    observation_space = gymnasium.spaces.Discrete(3, start=10)
    action_space = gymnasium.spaces.Discrete(2, start=-1)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = 0
        return 10 + self.state, {}

    def step(self, action):
        if action == 0:
            self.state = (self.state + 1) % 3
        return 10 + self.state, 0.0, False, False, {}


def test_sample_env_shifts_discrete_spaces_with_a_start_to_zero() -> None:
    moves = iter([0, -1, 0, 0])  # states 0 -> 1 -> 1 -> 2 -> 0, stored from 0
    data = sample_env(
        _ShiftedChain(), lambda obs, rng: next(moves), n_trajectories=1, horizon=4, rng=0
    )
    assert data.states.tolist() == [0, 1, 1, 2]
    assert data.actions.tolist() == [1, 0, 1, 1]
    assert data.next_states.tolist() == [1, 1, 2, 0]


def _rows(traj: list[int]) -> Transitions:
    """Transitions whose state is their row number, in the trajectories ``traj`` (row order)."""
    n = len(traj)
    rows = torch.arange(n)
    return Transitions(
        states=rows, actions=torch.zeros(n, dtype=torch.int64), next_states=rows + 1,
        trajectory_ids=torch.tensor(traj, dtype=torch.int64), steps=rows.clone(),
        terminated=rows % 3 == 0, truncated=rows % 4 == 0,
    )  # fmt: skip


def test_subsample_keeps_every_mth_row_of_each_trajectory_by_hand() -> None:
    # trajectory 5 at rows 0, 1, 2, 5, 6; trajectory 2 at rows 3, 4, 7 (interleaved on purpose)
    data = _rows([5, 5, 5, 2, 2, 5, 5, 2])
    kept = data.subsample(2)
    # trajectory 5: its rows 0, 2, 6 (positions 0, 2, 4); trajectory 2: rows 3, 7 (positions 0, 2)
    assert kept.states.tolist() == [0, 2, 3, 6, 7]
    assert kept.next_states.tolist() == [1, 3, 4, 7, 8]  # each row keeps its own successor
    assert kept.terminated.tolist() == [True, False, True, True, False]
    assert kept.truncated.tolist() == [True, False, False, False, False]
    assert data.subsample(1) is data
    assert data.subsample(100).states.tolist() == [0, 3]  # the first row of each trajectory
    assert data.subsample(np.int64(2)).states.tolist() == [0, 2, 3, 6, 7]
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="must be an integer >= 1"):
            data.subsample(bad)  # type: ignore[arg-type]


def test_subsample_counts_steps_not_rows() -> None:
    # one trajectory stored last step first: every 2nd step from the first is steps 0, 2, 4
    data = _rows([0] * 6)
    data = dataclasses.replace(data, steps=torch.tensor([5, 4, 3, 2, 1, 0]))
    kept = data.subsample(2)
    assert kept.steps.tolist() == [4, 2, 0]  # in the data's row order
    assert kept.states.tolist() == [1, 3, 5]
    empty = data.select(torch.zeros(6, dtype=torch.bool))
    assert len(empty.subsample(3).states) == 0


@settings(max_examples=60, deadline=None)
@given(
    traj=st.lists(st.integers(0, 4), min_size=1, max_size=40),
    every=st.integers(1, 7),
    seed=st.integers(0, 2**32 - 1),
)
def test_subsample_is_a_loop_over_each_trajectorys_steps(
    traj: list[int], every: int, seed: int
) -> None:
    ids = np.asarray(traj)
    steps = np.random.default_rng(seed).permutation(len(ids))  # any order of the steps
    data = dataclasses.replace(_rows(traj), steps=torch.from_numpy(steps))
    keep = np.zeros(len(ids), dtype=bool)
    for t in np.unique(ids):
        rows = np.flatnonzero(ids == t)
        keep[rows[np.argsort(steps[rows], kind="stable")][::every]] = True
    assert data.subsample(every).states.tolist() == np.flatnonzero(keep).tolist()
