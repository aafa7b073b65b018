"""lfd_torch.minari_io: Minari datasets to and from Transitions (the optional minari extra).

Every test writes under a temporary MINARI_DATASETS_PATH, never under ~/.minari.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
import torch

minari = pytest.importorskip("minari")

import lfd_torch.envs  # noqa: E402, F401  (registers lfd/Garnet-v0)
from lfd_torch.data import ALL_FIELDS, DataError, Transitions, sample_env  # noqa: E402
from lfd_torch.minari_io import load_minari, local_minari_root, to_minari  # noqa: E402

META = dict(author="tests", author_email="tests@example.org", code_permalink="https://x.org/c")


@pytest.fixture
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    path = tmp_path / "minari-root"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


def _random_policy(n: int) -> Any:
    return lambda obs, gen: int(gen.integers(n))


def _assert_same(got: Transitions, want: Transitions) -> None:
    for name in ALL_FIELDS:
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype, name
        assert torch.equal(a, b), name


def _raw_episodes(dataset_id: str) -> list[Any]:
    """The episodes as Minari itself reads them back (independent of lfd_torch)."""
    return list(minari.load_dataset(dataset_id).iterate_episodes())


# --------------------------------------------------------------------------- DataCollector
@pytest.mark.integration
def test_load_dataset_made_by_minari_data_collector(root: Path) -> None:
    pytest.importorskip("jax")  # DataCollector needs minari[create]
    # max_episode_steps=12: random CartPole episodes both terminate (pole falls) and truncate
    env = minari.DataCollector(gymnasium.make("CartPole-v1", max_episode_steps=12))
    env.action_space.seed(0)
    rollout: list[dict[str, list[Any]]] = []  # what the env really produced, step by step
    for episode in range(6):
        obs, _ = env.reset(seed=episode)
        ep: dict[str, list[Any]] = {"obs": [obs], "act": [], "term": [], "trunc": []}
        done = False
        while not done:
            action = env.action_space.sample()
            obs, _, term, trunc, _ = env.step(action)
            for key, value in (("obs", obs), ("act", action), ("term", term), ("trunc", trunc)):
                ep[key].append(value)
            done = term or trunc
        rollout.append(ep)
    env.create_dataset(
        "cartpole/random-v0", eval_env="CartPole-v1", algorithm_name="random",
        description="test", **META,
    )
    env.close()
    assert any(ep["term"][-1] for ep in rollout) and any(ep["trunc"][-1] for ep in rollout)

    truth = _raw_episodes("cartpole/random-v0")
    assert len(truth) == len(rollout)
    for ep, raw in zip(rollout, truth, strict=True):  # Minari stored what the env produced
        np.testing.assert_array_equal(raw.observations, np.stack(ep["obs"]))
        np.testing.assert_array_equal(raw.actions, ep["act"])

    expected = {
        "states": np.concatenate([e.observations[:-1] for e in truth]),
        "next_states": np.concatenate([e.observations[1:] for e in truth]),
        "actions": np.concatenate([e.actions for e in truth]),
        "terminated": np.concatenate([e.terminations for e in truth]),
        "truncated": np.concatenate([e.truncations for e in truth]),
        "trajectory_ids": np.concatenate([np.full(len(e), i) for i, e in enumerate(truth)]),
        "steps": np.concatenate([np.arange(len(e)) for e in truth]),
    }
    assert expected["terminated"].sum() + expected["truncated"].sum() == len(rollout)
    dataset_dir = root / "cartpole" / "random-v0"
    for source in ("cartpole/random-v0", dataset_dir, str(dataset_dir), dataset_dir / "data"):
        data = load_minari(source)
        assert data.states.dtype == torch.float32 and data.states.shape == (len(data), 4)
        assert data.actions.dtype == torch.int64
        assert data.terminated.dtype == torch.bool and data.truncated.dtype == torch.bool
        got = data.as_numpy()
        for name, want in expected.items():
            np.testing.assert_array_equal(got[name], want, err_msg=name)


# --------------------------------------------------------------------------- round trips
def test_round_trip_float_observations(root: Path) -> None:
    env = gymnasium.make("CartPole-v1")
    data = sample_env(env, _random_policy(2), n_trajectories=6, horizon=15, rng=0)
    assert data.has_terminals and bool(data.truncated.any())  # both kinds of episode end
    rewards = np.random.default_rng(1).normal(size=len(data))
    ds = to_minari(data, "lfd/cartpole-v0", env="CartPole-v1", rewards=rewards, **META)
    assert isinstance(ds, minari.MinariDataset)
    assert ds.total_episodes == 6 and ds.total_steps == len(data)
    assert ds.env_spec is not None and ds.env_spec.id == "CartPole-v1"
    assert (root / "lfd" / "cartpole-v0" / "data" / "metadata.json").is_file()

    back = load_minari("lfd/cartpole-v0")
    _assert_same(back, data)
    # Independently, through Minari: episode i is trajectory i, observations chain s, ..., s'_T
    np_data = data.as_numpy()
    for i, raw in enumerate(_raw_episodes("lfd/cartpole-v0")):
        rows = np_data["trajectory_ids"] == i
        np.testing.assert_array_equal(raw.observations[:-1], np_data["states"][rows])
        np.testing.assert_array_equal(raw.observations[-1], np_data["next_states"][rows][-1])
        np.testing.assert_array_equal(raw.rewards, rewards[rows])
        np.testing.assert_array_equal(raw.terminations, np_data["terminated"][rows])


@pytest.mark.parametrize(
    "make",
    [
        lambda: gymnasium.make("FrozenLake-v1"),  # Discrete(16), terminates in holes / goal
        lambda: gymnasium.make("lfd/Garnet-v0", max_episode_steps=7),  # Discrete(100), truncates
    ],
    ids=["FrozenLake", "Garnet"],
)
def test_round_trip_discrete_observations(root: Path, make: Any) -> None:
    env = make()
    data = sample_env(env, _random_policy(int(env.action_space.n)), n_trajectories=8,
                      horizon=12, rng=3)
    assert data.is_tabular
    data.to_minari("lfd/discrete-v0", env=env, algorithm_name="uniform", **META)  # the method
    back = load_minari("lfd/discrete-v0")
    _assert_same(back, data)
    raw = _raw_episodes("lfd/discrete-v0")
    assert [len(e) for e in raw] == torch.bincount(data.trajectory_ids).tolist()
    assert all(e.terminations[-1] or e.truncations[-1] for e in raw)


def test_discrete_starts_are_shifted_both_ways(root: Path) -> None:
    # states index Discrete(6, start=5) observations 5..10, actions index Discrete(3, start=-1)
    data = Transitions.from_numpy(
        states=[0, 1, 2, 5, 4],
        actions=[0, 2, 1, 1, 0],
        next_states=[1, 2, 3, 4, 0],
        trajectory_ids=[0, 0, 0, 1, 1],
        steps=[0, 1, 2, 0, 1],
        terminated=[False, False, True, False, False],
        truncated=[False, False, False, False, True],
    )
    obs_space = gymnasium.spaces.Discrete(6, start=5)
    act_space = gymnasium.spaces.Discrete(3, start=-1)
    to_minari(data, "shift-v0", env=None, observation_space=obs_space, action_space=act_space,
              **META)
    raw = _raw_episodes("shift-v0")
    np.testing.assert_array_equal(raw[0].observations, [5, 6, 7, 8])
    np.testing.assert_array_equal(raw[1].observations, [10, 9, 5])
    np.testing.assert_array_equal(raw[0].actions, [-1, 1, 0])
    np.testing.assert_array_equal(raw[1].actions, [0, -1])
    _assert_same(load_minari("shift-v0"), data)


def test_box_observations_keep_their_shape_in_minari(root: Path) -> None:
    gen = np.random.default_rng(5)
    obs = gen.normal(size=(4, 6)).astype(np.float32)  # one trajectory of 3 steps, obs 2 x 3
    data = Transitions.from_numpy(
        states=obs[:-1], actions=[0, 1, 1], next_states=obs[1:], trajectory_ids=[0, 0, 0],
        steps=[0, 1, 2], terminated=[False, False, True],
    )
    space = gymnasium.spaces.Box(-np.inf, np.inf, (2, 3), np.float32)
    to_minari(data, "box23-v0", env=None, observation_space=space,
              action_space=gymnasium.spaces.Discrete(2), **META)
    (raw,) = _raw_episodes("box23-v0")
    np.testing.assert_array_equal(raw.observations, obs.reshape(4, 2, 3))
    _assert_same(load_minari("box23-v0"), data)


def test_unflagged_end_is_written_truncated_and_order_is_by_trajectory_then_step(
    root: Path,
) -> None:
    # rows out of order, trajectory ids 7 and 3, no flags at all
    data = Transitions.from_numpy(
        states=np.array([[1.0], [0.0], [5.0], [2.0]], dtype=np.float32),
        actions=[1, 0, 1, 0],
        next_states=np.array([[2.0], [1.0], [6.0], [3.0]], dtype=np.float32),
        trajectory_ids=[7, 7, 3, 7],
        steps=[1, 0, 0, 2],
    )
    to_minari(data, "unflagged-v0", env=None, **META)
    raw = _raw_episodes("unflagged-v0")
    np.testing.assert_array_equal(raw[0].observations, [[5.0], [6.0]])  # trajectory 3 first
    np.testing.assert_array_equal(raw[1].observations, [[0.0], [1.0], [2.0], [3.0]])
    np.testing.assert_array_equal(raw[1].truncations, [False, False, True])
    assert not raw[1].terminations.any()
    back = load_minari("unflagged-v0")
    np.testing.assert_array_equal(back.trajectory_ids.numpy(), [0, 1, 1, 1])
    np.testing.assert_array_equal(back.steps.numpy(), [0, 0, 1, 2])
    np.testing.assert_array_equal(back.states.numpy().ravel(), [5.0, 0.0, 1.0, 2.0])
    np.testing.assert_array_equal(back.actions.numpy(), [1, 0, 1, 0])
    np.testing.assert_array_equal(back.truncated.numpy(), [True, False, False, True])
    assert not back.has_terminals


# --------------------------------------------------------------------------- refusals
def _tabular(steps: list[int], next_states: list[int] | None = None) -> Transitions:
    n = len(steps)
    return Transitions.from_numpy(
        states=np.arange(n),
        actions=np.zeros(n, dtype=np.int64),
        next_states=np.arange(1, n + 1) if next_states is None else next_states,
        trajectory_ids=np.zeros(n, dtype=np.int64),
        steps=steps,
    )


def test_to_minari_refuses_gaps_and_broken_chains_and_writes_nothing(root: Path) -> None:
    with pytest.raises(DataError, match=r"trajectory 0 has steps \[0, 1, 3\], not 0..2"):
        to_minari(_tabular([0, 1, 3]), "gap-v0", env=None, **META)
    with pytest.raises(DataError, match=r"next_states\[0\] = 5 but the state at step 1 is 1"):
        to_minari(_tabular([0, 1, 2], next_states=[5, 2, 3]), "gap-v0", env=None, **META)
    assert not (root / "gap-v0").exists()
    with pytest.raises(DataError, match="state indices go up to 3"):
        to_minari(_tabular([0, 1, 2]), "gap-v0", env=None,
                  observation_space=gymnasium.spaces.Discrete(3), **META)
    with pytest.raises(DataError, match="not a Minari dataset id"):
        to_minari(_tabular([0, 1, 2]), "no-version", env=None, **META)
    with pytest.raises(DataError, match=r"rewards must be one float per transition, shape \(3,\)"):
        to_minari(_tabular([0, 1, 2]), "gap-v0", env=None, rewards=np.zeros(4), **META)
    assert not (root / "gap-v0").exists()
    with pytest.raises(ValueError, match="No storage implemented for no-such-format"):
        to_minari(_tabular([0, 1, 2]), "gap-v0", env=None, data_format="no-such-format", **META)
    assert not (root / "gap-v0").exists()  # the partial dataset Minari began was removed
    to_minari(_tabular([0, 1, 2]), "gap-v0", env=None, **META)
    with pytest.raises(DataError, match="already exists"):
        to_minari(_tabular([0, 1, 2]), "gap-v0", env=None, **META)


@pytest.mark.filterwarnings("ignore:`eval_env` is set to None", "ignore:env_spec is None")
def test_load_minari_refuses_unsupported_spaces(root: Path) -> None:
    from minari.data_collector.episode_buffer import EpisodeBuffer

    box_actions = EpisodeBuffer(
        observations=np.zeros((3, 2), dtype=np.float32),
        actions=np.zeros((2, 1), dtype=np.float32),
        rewards=np.zeros(2),
        terminations=np.array([False, True]),
        truncations=np.array([False, False]),
    )
    minari.create_dataset_from_buffers(
        "box-actions-v0", [box_actions],
        observation_space=gymnasium.spaces.Box(-1, 1, (2,), np.float32),
        action_space=gymnasium.spaces.Box(-1, 1, (1,), np.float32),
        algorithm_name="x", description="x", **META,
    )
    with pytest.raises(DataError, match=r"action space is Box\(.*Discrete actions only"):
        load_minari("box-actions-v0")

    multi_obs = EpisodeBuffer(
        observations=np.zeros((3, 2), dtype=np.int64),
        actions=np.zeros(2, dtype=np.int64),
        rewards=np.zeros(2),
        terminations=np.array([False, True]),
        truncations=np.array([False, False]),
    )
    minari.create_dataset_from_buffers(
        "multi-obs-v0", [multi_obs],
        observation_space=gymnasium.spaces.MultiDiscrete([3, 3]),
        action_space=gymnasium.spaces.Discrete(2),
        algorithm_name="x", description="x", **META,
    )
    with pytest.raises(DataError, match=r"observation space is MultiDiscrete.*Box.*Discrete"):
        load_minari("multi-obs-v0")


def test_missing_dataset_says_where_it_looked_and_never_downloads(root: Path) -> None:
    with pytest.raises(DataError) as info:
        load_minari("D4RL/door/human-v2")
    message = str(info.value)
    assert "'D4RL/door/human-v2' was not found locally" in message
    assert str(root) in message and str(local_minari_root()) == str(root)
    assert "never downloads" in message and "minari download D4RL/door/human-v2" in message
    assert "\n" not in message
    assert not (root / "D4RL").exists()  # nothing created, nothing fetched

    not_a_dataset = root.parent / "plain-dir"
    not_a_dataset.mkdir()
    with pytest.raises(DataError, match="is not a Minari dataset directory"):
        load_minari(not_a_dataset)
    with pytest.raises(DataError, match="neither a directory nor a dataset id"):
        load_minari(str(root.parent / "nowhere"))


def test_without_minari_the_error_names_the_extra(
    root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "minari", None)  # `import minari` now fails
    extra = 'Minari datasets need the minari extra: pip install "lfd_torch[minari]"'
    with pytest.raises(ImportError, match=extra.replace("[", r"\[").replace("]", r"\]")):
        load_minari("cartpole/expert-v0")
    with pytest.raises(ImportError, match="lfd_torch"):
        to_minari(_tabular([0, 1]), "x-v0", env=None)
    assert not root.exists()
