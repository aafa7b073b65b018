"""Learned rewards on continuous tasks: the network, a Gymnasium wrapper, and re-optimisation.

CSI's step 2 on vector observations reads step 1's Q-network (:class:`InverseBellmanReward`,
the exact head; :class:`StateValueReward`, the value head) or is an MLP regression head:
``R(s, a)`` is the ``a``-th output of a network over the observation. :class:`RewardNetwork` is
that head as a module with a documented input, ``forward(obs [N, obs_dim], action_onehot [N,
A]) -> [N]``, saved as ``reward.pt`` (a dict of tensors and plain values, loadable with
``torch.load(path, weights_only=True)``). :class:`LearnedReward` is a ``gymnasium.Wrapper``
that replaces the env's reward by the network's, so that any RL agent can re-optimise it;
:func:`reoptimise` does that with stable-baselines3's DQN and rl-zoo3's hyperparameters for the
task (the ``rl`` extra), and scores the agent's greedy policy by the env's true return
(docs/spec.md section 10).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from torch import Tensor, nn

from lfd_torch.atomic import atomic_open
from lfd_torch.features import ObservationFeatures
from lfd_torch.scores import MLPScore

__all__ = [
    "RL_EXTRA_MESSAGE",
    "DQN_HYPERPARAMS",
    "dqn_steps",
    "LearnedReward",
    "RewardNetwork",
    "InverseBellmanReward",
    "StateValueReward",
    "load_reward",
    "reoptimise",
]

FORMAT = "lfd_torch.reward/1"
JSTAR_FORMAT = "lfd_torch.reward-jstar/1"
VALUE_FORMAT = "lfd_torch.reward-value/1"
_FORMATS = f"{FORMAT}, {JSTAR_FORMAT} or {VALUE_FORMAT}"
RL_EXTRA_MESSAGE = (
    "re-optimising a learned reward needs the rl extra (stable-baselines3): "
    'pip install "lfd_torch[rl]"'
)

# rl-zoo3's DQN hyperparameters (hyperparams/dqn.yml of rl-zoo3 2.9) for the control tasks
DQN_HYPERPARAMS: dict[str, dict[str, Any]] = {
    "CartPole-v1": dict(
        n_timesteps=50_000,
        learning_rate=2.3e-3,
        batch_size=64,
        buffer_size=100_000,
        learning_starts=1000,
        gamma=0.99,
        target_update_interval=10,
        train_freq=256,
        gradient_steps=128,
        exploration_fraction=0.16,
        exploration_final_eps=0.04,
        net_arch=[256, 256],
    ),
    "Acrobot-v1": dict(
        n_timesteps=100_000,
        learning_rate=6.3e-4,
        batch_size=128,
        buffer_size=50_000,
        learning_starts=0,
        gamma=0.99,
        target_update_interval=250,
        train_freq=4,
        gradient_steps=-1,
        exploration_fraction=0.12,
        exploration_final_eps=0.1,
        net_arch=[256, 256],
    ),
    "MountainCar-v0": dict(
        n_timesteps=120_000,
        learning_rate=4e-3,
        batch_size=128,
        buffer_size=10_000,
        learning_starts=1000,
        gamma=0.98,
        target_update_interval=600,
        train_freq=16,
        gradient_steps=8,
        exploration_fraction=0.2,
        exploration_final_eps=0.07,
        net_arch=[256, 256],
    ),
    # rl-zoo3 lists the same DQN settings for LunarLander-v3 as for Acrobot-v1
}
DQN_HYPERPARAMS["LunarLander-v3"] = dict(DQN_HYPERPARAMS["Acrobot-v1"])
"""Used for a task of this table; any other task gets CartPole's."""


class _ObservationQ(nn.Module):
    """The part every reward module shares: an MLP over the raw observations (``net``), its
    ``obs_dim`` and ``n_actions``, and :meth:`_q`, its float64 outputs ``[N, A]``."""

    def __init__(self, net: MLPScore) -> None:
        super().__init__()
        if not isinstance(net.features, ObservationFeatures):
            raise TypeError(f"{type(self).__name__} needs an MLP over ObservationFeatures")
        self.net = net
        self.obs_dim, self.n_actions = net.features.dim, net.n_actions

    def _q(self, obs: Tensor) -> Tensor:
        x = torch.as_tensor(obs).reshape(-1, self.obs_dim).to(torch.float64)
        return self.net(x).to(torch.float64)


class RewardNetwork(_ObservationQ):
    """``R(s, a) = net(s)[a]``: an MLP over the observation with one output per action.

    ``forward(obs, action_onehot)`` takes observations ``[N, obs_dim]`` and one-hot actions
    ``[N, A]`` and returns the rewards ``[N]`` (float64); :meth:`table` gives every action's
    reward ``[N, A]``.
    """

    def __init__(self, net: MLPScore) -> None:
        super().__init__(net)
        self.hidden = _hidden(net)

    @classmethod
    def build(
        cls,
        obs_dim: int,
        n_actions: int,
        hidden: Sequence[int] = (64, 64),
        activation: str = "relu",
    ) -> RewardNetwork:
        return cls(
            MLPScore(
                ObservationFeatures(obs_dim), n_actions, hidden=tuple(hidden), activation=activation
            )
        )

    def table(self, obs: Tensor) -> Tensor:
        return self._q(obs)

    def forward(self, obs: Tensor, action_onehot: Tensor) -> Tensor:
        return (self.table(obs) * action_onehot.to(torch.float64)).sum(-1)

    def save(self, path: str | os.PathLike[str]) -> None:
        """``reward.pt``: the architecture and the weights, nothing pickled (written atomically)."""
        _save(path, self.net, FORMAT)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RewardNetwork:
        """Read a ``reward.pt`` (``weights_only=True``: a file can never run code)."""
        payload = _read(path)
        if payload.get("format") != FORMAT:
            raise ValueError(f"{path} is not an lfd_torch reward network ({FORMAT})")
        return cls(_net(payload))


def _hidden(net: MLPScore) -> list[int]:
    """The hidden widths of an MLP score function."""
    return [m.out_features for m in net.net if isinstance(m, nn.Linear)][:-1]


def _save(path: str | os.PathLike[str], net: MLPScore, fmt: str, **extra: Any) -> None:
    """A reward module's ``reward.pt``: its format, the MLP's architecture and weights, and
    ``extra`` plain values; nothing pickled, written atomically."""
    payload = {
        "format": fmt,
        "obs_dim": net.features.dim,
        "n_actions": net.n_actions,
        "hidden": _hidden(net),
        "activation": net.activation,
        # the parameters' dtype (files without it hold float32 networks, the CLI's)
        "dtype": str(next(net.parameters()).dtype).removeprefix("torch."),
        **extra,
        "state_dict": dict(net.state_dict()),
    }
    with atomic_open(path) as f:
        torch.save(payload, f)


def _read(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A ``reward.pt``'s payload (``weights_only=True``: a file can never run code)."""
    payload = torch.load(Path(path), weights_only=True, map_location="cpu")
    if not isinstance(payload, dict):
        raise ValueError(f"{path} is not an lfd_torch reward ({_FORMATS})")
    return payload


def _net(payload: dict[str, Any]) -> MLPScore:
    """The MLP of a ``reward.pt`` payload, its weights loaded."""
    net = MLPScore(
        ObservationFeatures(payload["obs_dim"]),
        payload["n_actions"],
        hidden=tuple(payload["hidden"]),
        # files written before the activation was a choice hold ReLU networks
        activation=payload.get("activation", "relu"),
    )
    dtype = payload.get("dtype", "float32")
    if dtype not in _DTYPES:
        raise ValueError(f"reward.pt: parameter dtype {dtype!r} is not one of {sorted(_DTYPES)}")
    net.to(_DTYPES[dtype])
    net.load_state_dict(payload["state_dict"])
    return net


_DTYPES = {
    "float32": torch.float32,
    "float64": torch.float64,
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
}


class InverseBellmanReward(_ObservationQ):
    """The inverse optimal Bellman image of a Q-network on transitions, with no regression:
    ``r(s, a, s') = Q(s, a) - gamma (1 - terminated) max_b Q(s', b)``.

    Its mean over ``s'`` is ``J*Q(s, a)`` (Eq. (11) of the paper with the expectation sampled),
    so by Theorem 2 the optimal policy of this reward is the greedy policy of ``Q``, on the
    dynamics the transitions come from, whatever they are. It is CSI's ``exact`` head on vector
    observations: step 1's Q-network is the reward, read on each transition the agent makes.
    :meth:`transition` takes ``obs [N, obs_dim]``, actions ``[N]``, ``next_obs [N, obs_dim]``
    and ``terminated [N]``; saved as ``reward.pt`` like :class:`RewardNetwork`.
    """

    def __init__(self, net: MLPScore, gamma: float) -> None:
        super().__init__(net)
        if not 0 <= gamma < 1:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        self.gamma = float(gamma)

    def transition(
        self, obs: Tensor, actions: Tensor, next_obs: Tensor, terminated: Tensor
    ) -> Tensor:
        q = self._q(obs).gather(-1, torch.as_tensor(actions).long().reshape(-1, 1)).squeeze(-1)
        live = 1.0 - torch.as_tensor(terminated).to(torch.float64).reshape(-1)
        return q - self.gamma * live * self._q(next_obs).amax(-1)

    def save(self, path: str | os.PathLike[str]) -> None:
        _save(path, self.net, JSTAR_FORMAT, gamma=self.gamma)


class StateValueReward(_ObservationQ):
    """A state reward from a Q-network: ``R(s) = max_b Q(s, b)``, the same for every action.

    CSI's ``value`` head on vector observations (:func:`lfd_torch.trainers.csi.value_reward`
    on tables): step 1's value function is the reward. It sees the observation only, so it is
    state-only by construction. ``forward(obs [N, obs_dim], action_onehot [N, A]) -> [N]`` and
    :meth:`table` ``-> [N, A]`` as :class:`RewardNetwork`; saved as ``reward.pt`` the same way.
    """

    def table(self, obs: Tensor) -> Tensor:
        return self._q(obs).amax(-1, keepdim=True).expand(-1, self.n_actions)

    def forward(self, obs: Tensor, action_onehot: Tensor) -> Tensor:
        return (self.table(obs) * action_onehot.to(torch.float64)).sum(-1)

    def save(self, path: str | os.PathLike[str]) -> None:
        _save(path, self.net, VALUE_FORMAT)


AnyReward = RewardNetwork | InverseBellmanReward | StateValueReward


def load_reward(path: str | os.PathLike[str]) -> AnyReward:
    """A ``reward.pt`` of any kind, read once (``weights_only=True``: a file can never run
    code)."""
    payload = _read(path)
    kind = payload.get("format")
    if kind == FORMAT:
        return RewardNetwork(_net(payload))
    if kind == VALUE_FORMAT:
        return StateValueReward(_net(payload))
    if kind != JSTAR_FORMAT:
        raise ValueError(f"{path} is not an lfd_torch reward ({_FORMATS})")
    return InverseBellmanReward(_net(payload), payload["gamma"])


class LearnedReward(gymnasium.Wrapper):
    """Replaces the env's reward by the learned one: ``model(obs, onehot(action))`` of the
    observation the action was taken in (a :class:`RewardNetwork` or
    :class:`StateValueReward`), or ``model.transition(obs,
    action, next_obs, terminated)`` of the whole transition (an :class:`InverseBellmanReward`);
    ``info["true_reward"]`` keeps the env's own. Observations, actions, termination and
    truncation are the env's."""

    def __init__(self, env: gymnasium.Env, model: AnyReward) -> None:
        super().__init__(env)
        if not isinstance(env.action_space, gymnasium.spaces.Discrete):
            raise ValueError(f"LearnedReward needs a Discrete action space, got {env.action_space}")
        if int(env.action_space.n) != model.n_actions:
            raise ValueError(
                f"the reward network has {model.n_actions} actions, the env {env.action_space.n}"
            )
        self.model = model
        self._obs: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        space = self.env.action_space
        assert isinstance(space, gymnasium.spaces.Discrete)  # checked in __init__
        a = int(action) - int(space.start)
        x = torch.as_tensor(np.asarray(self._obs, dtype=np.float64)).reshape(1, -1)
        obs, true_reward, terminated, truncated, info = self.env.step(action)
        with torch.no_grad():
            if isinstance(self.model, InverseBellmanReward):
                nxt = torch.as_tensor(np.asarray(obs, dtype=np.float64)).reshape(1, -1)
                done = torch.tensor([bool(terminated)])
                reward = float(self.model.transition(x, torch.tensor([a]), nxt, done)[0])
            else:
                reward = float(self.model.table(x)[0, a])
        self._obs = obs
        return obs, reward, terminated, truncated, {**info, "true_reward": true_reward}


def dqn_steps(task: str, steps: int | None = None) -> int:
    """The environment steps :func:`reoptimise` trains DQN for: ``steps``, else rl-zoo3's
    ``n_timesteps`` for ``task`` (CartPole's for a task it has none for)."""
    if steps is not None:
        return int(steps)
    return int(DQN_HYPERPARAMS.get(task, DQN_HYPERPARAMS["CartPole-v1"])["n_timesteps"])


def reoptimise(
    make_env: Any,
    model: AnyReward,
    *,
    task: str,
    steps: int | None = None,
    gamma: float | None = None,
    seed: int = 0,
) -> Any:
    """Train stable-baselines3's DQN on ``LearnedReward(make_env(), model)`` with rl-zoo3's
    hyperparameters for ``task`` (``steps`` overrides their ``n_timesteps``, ``gamma`` their
    discount: a reward learned as ``J*Q`` for one discount makes the expert optimal for that
    discount, not for another); returns the agent.
    Raises ImportError with :data:`RL_EXTRA_MESSAGE` without stable-baselines3."""
    try:
        from stable_baselines3 import DQN
    except ImportError as err:
        raise ImportError(RL_EXTRA_MESSAGE) from err
    hp = dict(DQN_HYPERPARAMS.get(task, DQN_HYPERPARAMS["CartPole-v1"]))
    hp.pop("n_timesteps")
    total = dqn_steps(task, steps)
    net_arch = hp.pop("net_arch")
    if gamma is not None:
        hp["gamma"] = gamma
    env = LearnedReward(make_env(), model)
    env.reset(seed=seed)
    agent = DQN(
        "MlpPolicy",
        env,
        seed=seed,
        verbose=0,
        device="cpu",
        policy_kwargs={"net_arch": net_arch},
        **hp,
    )
    agent.learn(total_timesteps=total)
    return agent
