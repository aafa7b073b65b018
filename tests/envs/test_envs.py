"""Garnet MDPs and their Gymnasium environment (SPEC section 1; STYLE "Env tests")."""

from __future__ import annotations

import math
import pickle
import time
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import lfd_torch.envs as envs
from lfd_torch.envs import Garnet, GarnetEnv, load_mdp_npz, make_garnet
from lfd_torch.envs.garnet import grid_coords
from lfd_torch.mdp import TabularMDP, bellman_residual, solve

OBS_TYPES = ["index", "coords", "onehot"]


@pytest.fixture(scope="module")
def garnet() -> Garnet:
    return make_garnet(2, seed=3)


def _arrays(g: Garnet) -> dict[str, np.ndarray]:
    return {
        "next_states": g.mdp.next_states.numpy(),
        "probs": g.mdp.probs.numpy(),
        "reward": g.mdp.reward.numpy(),
        "coords": g.coords,
    }


# --------------------------------------------------------------------------- construction
def test_same_seed_same_garnet_different_seed_differs() -> None:
    first, second, other = make_garnet(2, seed=7), make_garnet(2, seed=7), make_garnet(2, seed=8)
    for key, arr in _arrays(first).items():
        np.testing.assert_array_equal(arr, _arrays(second)[key], err_msg=key)
    assert torch.equal(first.expert_policy, second.expert_policy)
    assert not np.array_equal(_arrays(first)["next_states"], _arrays(other)["next_states"])
    assert not np.array_equal(_arrays(first)["probs"], _arrays(other)["probs"])
    assert not np.array_equal(_arrays(first)["reward"], _arrays(other)["reward"])


def test_shapes_dtypes_and_params(garnet: Garnet) -> None:
    mdp = garnet.mdp
    assert (garnet.n_states, garnet.n_actions, mdp.branching) == (100, 5, 5)
    assert mdp.next_states.dtype == torch.int64 and mdp.probs.dtype == torch.float64
    assert mdp.reward.dtype == torch.float64 and mdp.device == torch.device("cpu")
    assert garnet.coords.dtype == np.int64 and garnet.coords.shape == (100, 2)
    assert float(mdp.gamma) == pytest.approx(0.9)
    assert (garnet.n_dims, garnet.side, garnet.seed, garnet.sigma) == (2, 10, 3, 1.0)
    assert "seed=3" in repr(garnet)


def test_coords_are_row_major_grid(garnet: Garnet) -> None:
    index = np.ravel_multi_index(garnet.coords.T, (10, 10))
    np.testing.assert_array_equal(index, np.arange(100))
    np.testing.assert_array_equal(garnet.coords[13], [1, 3])


def test_probabilities_are_distributions(garnet: Garnet) -> None:
    p = garnet.mdp.probs
    assert bool((p >= 0).all())
    torch.testing.assert_close(p.sum(-1), torch.ones(100, 5, dtype=torch.float64))


def test_duplicate_successors_are_merged(garnet: Garnet) -> None:
    """Slots are sorted by state; every state with mass appears once; padding slots have 0 and
    repeat the state just before them."""
    ns, p = garnet.mdp.next_states, garnet.mdp.probs
    assert bool((ns[..., 1:] >= ns[..., :-1]).all())
    repeat = ns[..., 1:] == ns[..., :-1]
    assert bool((p[..., 1:][repeat] == 0).all())
    assert bool((p[..., 1:][~repeat] > 0).all()) and bool((p[..., 0] > 0).all())
    assert bool(repeat.any()), "sigma=1 on a 10x10 grid should produce some duplicates"


def test_reward_states(garnet: Garnet) -> None:
    r = garnet.mdp.reward
    assert set(r.unique().tolist()) <= {0.0, 1.0}
    assert bool((r == r[:, :1]).all()), "R_E must be state-only"
    assert int(r[:, 0].sum()) == round(garnet.n_states / 10)


def _weighted_mean_distance(g: Garnet) -> float:
    ns, p = g.mdp.next_states.numpy(), g.mdp.probs.numpy()
    dist = np.linalg.norm(g.coords[ns] - g.coords[:, None, None, :], axis=-1)
    return float((p * dist).sum(-1).mean())


def _monte_carlo_distance(n_dims: int, side: int, sigma: float, draws: int) -> tuple[float, float]:
    """E||clip(rint(x + sigma z)) - x|| over x uniform on the grid, by an independent simulation;
    returns (mean, standard error)."""
    rng = np.random.default_rng(12345)
    coords = grid_coords(n_dims, side)
    pts = coords[:, None, :] + sigma * rng.standard_normal((len(coords), draws, n_dims))
    pts = np.clip(np.rint(pts), 0, side - 1)
    dist = np.linalg.norm(pts - coords[:, None, :], axis=-1).ravel()
    return float(dist.mean()), float(dist.std() / math.sqrt(dist.size))


@pytest.mark.parametrize("sigma", [0.5, 1.0, 2.0])
def test_successors_are_near_their_state(sigma: float) -> None:
    g = make_garnet(2, sigma=sigma, seed=11)
    observed = _weighted_mean_distance(g)
    expected, se_mc = _monte_carlo_distance(2, 10, sigma, draws=400)
    # Tolerance: the Dirichlet weights are independent of the draws, so each (s, a) row's weighted
    # mean is an unbiased draw of the expected distance; its spread over the S*A rows bounds the
    # standard error (conservatively: it includes the spread between border and interior states).
    ns, p = g.mdp.next_states.numpy(), g.mdp.probs.numpy()
    rows = (p * np.linalg.norm(g.coords[ns] - g.coords[:, None, None, :], axis=-1)).sum(-1)
    se_rows = rows.std() / math.sqrt(rows.size)
    assert abs(observed - expected) < 5 * math.hypot(se_rows, se_mc), (observed, expected)
    # Without clipping the distance would be larger: the borders pull successors inwards.
    unclipped = np.linalg.norm(
        np.rint(sigma * np.random.default_rng(1).standard_normal((200_000, 2))), axis=-1
    ).mean()
    if sigma >= 1.0:
        assert observed < unclipped


def test_distance_scales_with_sigma() -> None:
    near = _weighted_mean_distance(make_garnet(2, sigma=0.5, seed=5))
    far = _weighted_mean_distance(make_garnet(2, sigma=2.0, seed=5))
    assert far > near + 0.5


def test_expert_is_one_hot_and_optimal(garnet: Garnet) -> None:
    pi, q = garnet.expert_policy, garnet.expert_q
    assert pi.dtype == torch.float64 and pi.shape == (100, 5)
    assert bool(((pi == 0) | (pi == 1)).all()) and bool((pi.sum(-1) == 1).all())
    torch.testing.assert_close(q.gather(-1, garnet.expert_actions[:, None]).squeeze(-1), q.amax(-1))
    assert float(bellman_residual(garnet.mdp, q)) < 1e-8
    # Ties go to the lowest optimal action, so the expert is exactly solve()'s policy.
    assert torch.equal(pi, solve(garnet.mdp).policy)


def test_three_dimensional_garnet_builds() -> None:
    g = make_garnet(3, seed=0)
    assert g.n_states == 1000 and g.coords.shape == (1000, 3)
    assert int(g.mdp.reward[:, 0].sum()) == 100
    assert bool((g.expert_policy.sum(-1) == 1).all())


@pytest.mark.slow
def test_five_dimensional_garnet_builds_quickly() -> None:
    start = time.perf_counter()
    g = make_garnet(5, seed=0)
    elapsed = time.perf_counter() - start
    assert g.n_states == 100_000 and g.mdp.next_states.shape == (100_000, 5, 5)
    torch.testing.assert_close(g.mdp.probs.sum(-1), torch.ones(100_000, 5, dtype=torch.float64))
    assert float(bellman_residual(g.mdp, g.expert_q)) < 1e-8
    print(f"make_garnet(5): {elapsed:.1f} s")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_dims": 0}, "n_dims"),
        ({"side": 0}, "side"),
        ({"n_actions": 0}, "n_actions"),
        ({"branching": 0}, "branching"),
        ({"side": 2.5}, "side"),
        ({"sigma": 0.0}, "sigma"),
        ({"sigma": float("nan")}, "sigma"),
        ({"reward_fraction": 1.5}, "reward_fraction"),
        ({"gamma": 1.0}, "gamma"),
        ({"gamma": -0.1}, "gamma"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_arguments_raise(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_garnet(**kwargs)  # type: ignore[arg-type]


@settings(max_examples=25, deadline=None)
@given(
    n_dims=st.integers(1, 3),
    side=st.integers(1, 4),
    n_actions=st.integers(1, 3),
    branching=st.integers(1, 6),
    sigma=st.floats(0.1, 3.0),
    reward_fraction=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**32),
)
def test_any_parameters_give_a_valid_garnet(
    n_dims: int,
    side: int,
    n_actions: int,
    branching: int,
    sigma: float,
    reward_fraction: float,
    seed: int,
) -> None:
    g = make_garnet(
        n_dims,
        side=side,
        n_actions=n_actions,
        branching=branching,
        sigma=sigma,
        reward_fraction=reward_fraction,
        seed=seed,
    )
    s = side**n_dims
    assert g.mdp.next_states.shape == (s, n_actions, branching)
    g.mdp.validate()
    assert int(g.mdp.reward[:, 0].sum()) == round(reward_fraction * s)
    assert bool((g.expert_policy.sum(-1) == 1).all())


# --------------------------------------------------------------------------- files
def test_save_load_round_trip(garnet: Garnet, tmp_path) -> None:
    file = garnet.save(tmp_path / "run")
    assert file.name == "mdp.npz" and file.parent == tmp_path / "run"
    assert [p.name for p in file.parent.iterdir()] == ["mdp.npz"], "temporary file left behind"
    with np.load(file, allow_pickle=False) as npz:
        assert sorted(npz.files) == ["coords", "gamma", "next_states", "probs", "reward"]
        assert npz["gamma"].shape == () and npz["gamma"].dtype == np.float64
    loaded = Garnet.load(tmp_path / "run")
    for key, arr in _arrays(garnet).items():
        np.testing.assert_array_equal(arr, _arrays(loaded)[key], err_msg=key)
    assert float(loaded.mdp.gamma) == float(garnet.mdp.gamma)
    assert torch.equal(loaded.expert_policy, garnet.expert_policy)
    assert (loaded.n_dims, loaded.side, loaded.branching) == (2, 10, 5)
    assert loaded.seed is None and loaded.sigma is None
    mdp, coords = load_mdp_npz(file)
    assert isinstance(mdp, TabularMDP) and coords.shape == (100, 2)
    assert Garnet.load(garnet.save(tmp_path / "g.npz")).n_states == 100


def _write(path, **arrays) -> None:
    np.savez(path, **arrays)


@pytest.mark.parametrize(
    ("corrupt", "match"),
    [
        (lambda a: a.pop("probs"), r"lacks key\(s\) \['probs'\]"),
        (lambda a: a.update(coords=np.array([None] * 100, dtype=object)), "'coords' is an object"),
        (lambda a: a.update(probs=a["probs"][:, :, :4]), r"probs has shape \(100, 5, 4\)"),
        (lambda a: a.update(reward=a["reward"][:50]), r"reward must have shape \[S, A\]"),
        (lambda a: a.update(gamma=np.array([0.9])), "gamma must be a 0-d"),
        (lambda a: a.update(next_states=a["next_states"].astype(np.int32)), r"astype\(numpy"),
        (lambda a: a.update(coords=a["coords"][:, :1]), "not the row-major grid"),
        (lambda a: a.update(probs=a["probs"] * 0.5), "must sum to 1"),
    ],
)
def test_corrupted_file_raises_helpful_error(
    garnet: Garnet, tmp_path, monkeypatch: pytest.MonkeyPatch, corrupt, match: str
) -> None:
    arrays = dict(_arrays(garnet), gamma=np.asarray(0.9))
    corrupt(arrays)
    file = tmp_path / "mdp.npz"
    _write(file, **arrays)

    def no_pickle(*args, **kwargs):
        raise AssertionError("a pickle load was attempted")

    monkeypatch.setattr(pickle, "load", no_pickle)
    monkeypatch.setattr(pickle, "loads", no_pickle)
    with pytest.raises(ValueError, match=match):
        Garnet.load(file)


def test_pickle_file_is_refused(tmp_path) -> None:
    file = tmp_path / "mdp.npz"
    file.write_bytes(pickle.dumps({"next_states": 1}))
    with pytest.raises(ValueError, match="is a pickle, not an .npz archive"):
        load_mdp_npz(file)


# --------------------------------------------------------------------------- the environment
def _checked(env: gymnasium.Env, **kwargs: bool) -> list[warnings.WarningMessage]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, **kwargs)
    return caught


@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_env_checker_passes_without_warnings(garnet: Garnet, obs_type: str) -> None:
    # Built directly the env has no spec, so the checker cannot re-make it to try render modes
    # (and warns about that alone); there are no render modes, so the check is skipped here and
    # run in full below through gymnasium.make.
    caught = _checked(GarnetEnv(garnet=garnet, obs_type=obs_type), skip_render_check=True)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_env_checker_via_make(obs_type: str) -> None:
    env = gymnasium.make("lfd/Garnet-v0", n_dims=2, obs_type=obs_type, max_episode_steps=50)
    assert env.spec is not None and env.spec.max_episode_steps == 50
    assert [str(w.message) for w in _checked(env.unwrapped)] == []


def test_make_exposes_model_and_truncates() -> None:
    env = gymnasium.make("lfd/Garnet-v0", n_dims=2, obs_type="coords", max_episode_steps=50)
    base = env.unwrapped
    assert isinstance(base, GarnetEnv)
    assert isinstance(base.mdp, TabularMDP) and base.coords.shape == (100, 2)
    assert base.expert_policy.shape == (100, 5) and base.garnet.n_states == 100
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, base.coords[info["state"]].astype(np.float32))
    for t in range(50):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated and truncated == (t == 49)
    assert gymnasium.spec("lfd/Garnet-v0").max_episode_steps == 100


def test_registration_is_idempotent() -> None:
    import importlib

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        importlib.reload(envs)
    assert [str(w.message) for w in caught] == []
    assert "lfd/Garnet-v0" in gymnasium.registry


def _rollout(env: GarnetEnv, seed: int, actions: list[int]) -> tuple[list, list[float]]:
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for a in actions:
        obs, r, *_ = env.step(a)
        observations.append(obs)
        rewards.append(r)
    return observations, rewards


@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_same_seed_same_rollout(garnet: Garnet, obs_type: str) -> None:
    actions = [int(a) for a in np.random.default_rng(0).integers(5, size=200)]
    first = _rollout(GarnetEnv(garnet=garnet, obs_type=obs_type), 42, actions)
    second = _rollout(GarnetEnv(garnet=garnet, obs_type=obs_type), 42, actions)
    other = _rollout(GarnetEnv(garnet=garnet, obs_type=obs_type), 43, actions)
    np.testing.assert_array_equal(np.array(first[0]), np.array(second[0]))
    assert first[1] == second[1]
    assert not np.array_equal(np.array(first[0]), np.array(other[0]))


def test_env_seed_argument_names_the_mdp() -> None:
    a, b = GarnetEnv(seed=1), GarnetEnv(seed=2)
    assert not torch.equal(a.mdp.next_states, b.mdp.next_states)
    assert torch.equal(a.mdp.probs, GarnetEnv(seed=1).mdp.probs)


def test_step_matches_model(garnet: Garnet) -> None:
    env = GarnetEnv(garnet=garnet)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["state"] == int(obs)
    for _ in range(100):
        s = env.state
        a = int(env.action_space.sample())
        obs, r, terminated, truncated, info = env.step(a)
        assert isinstance(r, float) and r == float(garnet.mdp.reward[s, a])
        assert not terminated and not truncated and info["state"] == int(obs)
        succ = garnet.mdp.next_states[s, a][garnet.mdp.probs[s, a] > 0]
        assert int(obs) in succ.tolist()


def test_step_frequencies_match_probabilities(garnet: Garnet) -> None:
    env = GarnetEnv(garnet=garnet)
    p = garnet.mdp.probs.numpy()
    s, a = map(int, np.argwhere((p > 0.05).sum(-1) >= 3)[0])  # a row with 3+ likely successors
    n = 20_000
    env.reset(seed=2024)
    counts: dict[int, int] = {}
    for _ in range(n):
        env.reset(options={"state": s})
        _, _, _, _, info = env.step(a)
        counts[info["state"]] = counts.get(info["state"], 0) + 1
    ns = garnet.mdp.next_states[s, a].numpy()
    for state, prob in zip(ns, p[s, a], strict=True):
        if prob == 0:
            continue  # a merged padding slot: its state is counted under its first slot
        freq = counts.pop(int(state), 0) / n
        # Each count is Binomial(n, p): 5 standard deviations make a false failure ~1e-6 likely
        # per successor (and the seed is fixed, so the test is deterministic anyway).
        assert abs(freq - prob) < 5 * math.sqrt(prob * (1 - prob) / n), (state, freq, prob)
    assert counts == {}, "visited a state that is not a successor"


def test_uniform_start_distribution(garnet: Garnet) -> None:
    env = GarnetEnv(garnet=garnet)
    env.reset(seed=0)
    starts = np.array([env.reset()[1]["state"] for _ in range(5000)])
    counts = np.bincount(starts, minlength=100)
    # Each count is Binomial(5000, 0.01): mean 50, sd 7; 6 sd over 100 bins stays clear of noise.
    assert np.abs(counts - 50).max() < 6 * math.sqrt(5000 * 0.01 * 0.99)


def test_onehot_and_coords_observations(garnet: Garnet) -> None:
    onehot = GarnetEnv(garnet=garnet, obs_type="onehot")
    obs, info = onehot.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (100,) and obs[info["state"]] == 1.0
    assert obs.sum() == 1.0
    coords = GarnetEnv(garnet=garnet, obs_type="coords")
    obs, info = coords.reset(seed=0)
    assert obs.dtype == np.float32 and coords.observation_space.shape == (2,)
    np.testing.assert_array_equal(obs, garnet.coords[info["state"]])


def test_env_errors_say_how_to_fix(garnet: Garnet) -> None:
    with pytest.raises(ValueError, match="obs_type must be one of"):
        GarnetEnv(garnet=garnet, obs_type="pixels")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="render_mode=None"):
        GarnetEnv(garnet=garnet, render_mode="human")
    env = GarnetEnv(garnet=garnet)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"7 not in Discrete\(5\)"):
        env.step(7)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"state": 100})


def _docstring_garnet(n_dims: int, side: int, n_actions: int, branching: int, seed: int):
    """``make_garnet``'s documented recipe, redone with loops: dense P[s, a, s'] and R."""
    s_n = side**n_dims
    coords = np.array(np.unravel_index(np.arange(s_n), (side,) * n_dims)).T
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((s_n, n_actions, branching, n_dims))
    u = rng.random((s_n, n_actions, branching - 1))
    reward_states = rng.choice(s_n, size=round(0.1 * s_n), replace=False)
    p = np.zeros((s_n, n_actions, s_n))
    for s in range(s_n):
        for a in range(n_actions):
            cuts = [0.0, *sorted(u[s, a]), 1.0]
            for b in range(branching):
                point = [min(max(round(c), 0), side - 1) for c in coords[s] + z[s, a, b]]
                p[s, a, np.ravel_multi_index(tuple(point), (side,) * n_dims)] += (
                    cuts[b + 1] - cuts[b]
                )
    r = np.zeros((s_n, n_actions))
    r[reward_states] = 1.0
    return p, r


@pytest.mark.parametrize(("n_dims", "side", "n_actions", "branching"), [(1, 4, 2, 3), (2, 3, 3, 4)])
def test_the_garnet_follows_its_documented_recipe(
    n_dims: int, side: int, n_actions: int, branching: int
) -> None:
    for seed in range(3):
        g = make_garnet(n_dims, side=side, n_actions=n_actions, branching=branching, seed=seed)
        p, r = _docstring_garnet(n_dims, side, n_actions, branching, seed)
        np.testing.assert_allclose(g.mdp.dense_transitions().numpy(), p, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(g.mdp.reward.numpy(), r)
        # the expert: optimal for (P, R_E) by dense value iteration, ties to the lowest action
        q = np.zeros_like(r)
        for _ in range(600):
            q = r + 0.9 * p @ q.max(1)
        np.testing.assert_allclose(g.expert_q.numpy(), q, rtol=0, atol=1e-10)
        first_best = (q >= q.max(1, keepdims=True) - 1e-8).argmax(1)
        np.testing.assert_array_equal(g.expert_actions.numpy(), first_best)


def test_a_garnet_without_reward_has_the_expert_take_action_zero() -> None:
    g = make_garnet(2, reward_fraction=0.0, seed=4)  # Q* = 0: every action ties everywhere
    assert float(g.mdp.reward.abs().max()) == 0.0
    assert bool((g.expert_actions == 0).all())
