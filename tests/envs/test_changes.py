"""Changed dynamics of a Gymnasium task (``lfd_torch.envs.changes``, ``--transfer-env-kwargs``):
one CartPole step against the equations of motion by hand, the refusals, and the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lfd_torch import train
from lfd_torch.envs.changes import make_changed_env


def _cartpole_step(state, action, *, length=0.5, force_mag=10.0, masspole=0.1):
    """Barto, Sutton & Anderson's cart-pole, Euler step, written from the equations (gravity
    9.8, cart mass 1.0, tau 0.02; ``length`` is half the pole's)."""
    x, x_dot, theta, theta_dot = state
    total = 1.0 + masspole
    pml = masspole * length
    force = force_mag if action == 1 else -force_mag
    c, s = math.cos(theta), math.sin(theta)
    temp = (force + pml * theta_dot**2 * s) / total
    theta_acc = (9.8 * s - c * temp) / (length * (4.0 / 3.0 - masspole * c**2 / total))
    x_acc = temp - pml * theta_acc * c / total
    tau = 0.02
    return np.array(
        [x + tau * x_dot, x_dot + tau * x_acc, theta + tau * theta_dot, theta_dot + tau * theta_acc]
    )


@pytest.mark.parametrize(
    "changes",
    [{}, {"length": 1.0}, {"force_mag": 20.0}, {"length": 0.25, "masspole": 0.3}],
    ids=["none", "long-pole", "strong-force", "short-heavy-pole"],
)
def test_a_changed_cartpole_step_follows_the_equations(changes) -> None:
    env = make_changed_env("CartPole-v1", changes) if changes else None
    if env is None:
        import gymnasium as gym

        env = gym.make("CartPole-v1")
    env.reset(seed=0)
    start = np.array([0.01, -0.2, 0.05, 0.3])
    env.unwrapped.state = start.copy()
    for action in (1, 0, 1):
        obs, *_ = env.step(action)
        start = _cartpole_step(start, action, **changes)
        np.testing.assert_allclose(obs, start, rtol=1e-6, atol=1e-7)
    env.close()


@pytest.mark.parametrize(
    ("changes", "says"),
    [
        ({"pole": 1.0}, r"argument 'pole' \(attributes: force_mag"),
        ({"polemass_length": 1.0}, "derived from other attributes"),
        ({"length": "long"}, "takes a number"),
        ({"length": float("nan")}, "finite"),
        ({}, "non-empty"),
    ],
)
def test_a_bad_change_names_what_is_wrong(changes, says) -> None:
    with pytest.raises(ValueError, match=says):
        make_changed_env("CartPole-v1", changes)


def test_a_constructor_argument_goes_to_make() -> None:
    env = make_changed_env("Pendulum-v1", {"g": 9.81, "max_speed": 9.0})  # g: the constructor's
    assert env.unwrapped.g == 9.81 and env.unwrapped.max_speed == 9.0


DEMOS = ["--env", "CartPole-v1", "--demos", "docs/experts/CartPole-v1.npz"]
SMALL = ["--demo-episodes", "1", "--algo", "classif", "--score", "mlp", "--steps", "30"]
SMALL += ["--eval-episodes", "3", "--no-progress", "--nonexpert-trajectories", "0"]


@pytest.fixture
def repo(monkeypatch) -> Path:
    root = Path(__file__).resolve().parents[2]
    monkeypatch.chdir(root)
    return root


@pytest.mark.integration
def test_a_null_change_gives_the_tasks_returns(repo: Path, tmp_path: Path) -> None:
    """``gravity`` 9.8 is CartPole's own: the policy's returns there are the task's, seed for
    seed; a stronger gravity moves them."""
    got = {}
    for gravity in (9.8, 50.0):
        out = tmp_path / str(gravity)
        flags = ["--transfer-env-kwargs", json.dumps({"gravity": gravity}), "--out", str(out)]
        assert train.main([*DEMOS, *SMALL, *flags]) == 0
        got[gravity] = json.loads((out / "metrics.json").read_text())
        resolved = json.loads((out / "config.json").read_text())
        assert json.loads(resolved["transfer_env_kwargs"]) == {"gravity": gravity}
    same = got[9.8]
    assert same["transfer_return_mean"] == same["return_mean"]
    assert same["transfer_return_std"] == same["return_std"]
    assert got[50.0]["return_mean"] == same["return_mean"]  # the same policy on the task
    assert got[50.0]["transfer_return_mean"] < same["return_mean"]


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--transfer-env-kwargs", '{"pole": 2}'], "no numeric attribute"),
        (["--transfer-env-kwargs", "[1]"], "must be a JSON object"),
        (["--transfer-env-kwargs", "{length"], "is not JSON"),
    ],
)
def test_cli_refusals_are_one_line_and_leave_nothing(
    repo: Path, tmp_path: Path, capsys, flags, says
) -> None:
    out = tmp_path / "run"
    assert train.main([*DEMOS, *SMALL, *flags, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_a_garnet_changes_with_transfer_seed(tmp_path: Path, capsys) -> None:
    rc = train.main(["--transfer-env-kwargs", '{"x": 1}', "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2 and "--transfer-seed" in err and len(err.strip().splitlines()) == 1


def test_an_argument_that_changes_the_reward_or_the_spaces_is_refused() -> None:
    """A transfer target keeps the source's reward and interface: CartPole's
    ``sutton_barto_reward`` (the reward) and MountainCar's ``goal_velocity`` (when an episode
    ends) are not changes of dynamics."""
    for env_id, change in (
        ("CartPole-v1", {"sutton_barto_reward": True}),
        ("MountainCar-v0", {"goal_velocity": 0.1}),
    ):
        with pytest.raises(ValueError, match="not its dynamics"):
            make_changed_env(env_id, change)
