"""A Garnet MDP as a Gymnasium environment (layout of Gymnasium's ``classic_control``).

The environment samples the Garnet's dynamics: ``reset`` draws ``s_0`` uniformly (rho, SPEC
section 2) and ``step(a)`` draws ``s' ~ P(.|s, a)`` and pays ``R_E(s, a)``. Episodes never
terminate; registration (``lfd/Garnet-v0`` in :mod:`lfd_torch.envs`) truncates them with
``max_episode_steps``. The model is exposed, as in seals' tabular environments: ``env.unwrapped``
has ``.mdp``, ``.coords``, ``.expert_policy`` and ``.garnet``.
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from torch import Tensor

from lfd_torch.envs.garnet import Garnet, make_garnet
from lfd_torch.mdp import TabularMDP

__all__ = ["GarnetEnv", "ObsType"]

ObsType = Literal["index", "coords", "onehot"]
_OBS_TYPES = ("index", "coords", "onehot")


class GarnetEnv(gym.Env[Any, np.int64]):
    """Garnet MDP environment.

    Observations (``obs_type``):

    - ``"index"``: the state index, ``Discrete(S)``;
    - ``"coords"``: the grid point, ``Box(0, side - 1, (d,), float32)``;
    - ``"onehot"``: the indicator of the state, ``Box(0, 1, (S,), float32)``.

    Actions: ``Discrete(A)``. Reward: ``R_E(s, a)`` as a float. Every ``info`` has the state
    index under ``"state"``. ``reset(options={"state": s})`` starts from state ``s`` instead of a
    uniform draw.

    Args:
        garnet: wrap this Garnet; when given, the construction arguments below are ignored.
        n_dims, side, n_actions, branching, sigma, reward_fraction, gamma, seed: passed to
            :func:`~lfd_torch.envs.garnet.make_garnet` (``seed`` names the MDP; the episode
            randomness is seeded by ``reset(seed=...)``).
        obs_type: one of ``"index"``, ``"coords"``, ``"onehot"``.
        render_mode: must be ``None`` (nothing to render).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        *,
        garnet: Garnet | None = None,
        n_dims: int = 2,
        side: int = 10,
        n_actions: int = 5,
        branching: int = 5,
        sigma: float = 1.0,
        reward_fraction: float = 0.1,
        gamma: float = 0.9,
        seed: int = 0,
        obs_type: ObsType = "index",
        render_mode: str | None = None,
    ) -> None:
        if obs_type not in _OBS_TYPES:
            raise ValueError(f"obs_type must be one of {_OBS_TYPES}, got {obs_type!r}")
        if render_mode is not None:
            raise ValueError(
                f"GarnetEnv has no render modes (metadata {self.metadata}); "
                f"pass render_mode=None, got {render_mode!r}"
            )
        if garnet is None:
            garnet = make_garnet(
                n_dims,
                side=side,
                n_actions=n_actions,
                branching=branching,
                sigma=sigma,
                reward_fraction=reward_fraction,
                gamma=gamma,
                seed=seed,
            )
        elif not isinstance(garnet, Garnet):
            raise TypeError(
                f"garnet must be an lfd_torch.envs.Garnet, got {type(garnet).__name__}"
            )
        self.garnet = garnet
        self.obs_type = obs_type
        self.render_mode = render_mode

        s, a = garnet.n_states, garnet.n_actions
        self.action_space = spaces.Discrete(a)
        if obs_type == "index":
            self.observation_space: spaces.Space[Any] = spaces.Discrete(s)
        elif obs_type == "coords":
            hi = float(garnet.side - 1)
            self.observation_space = spaces.Box(0.0, hi, (garnet.n_dims,), np.float32)
        else:
            self.observation_space = spaces.Box(0.0, 1.0, (s,), np.float32)

        # numpy copies of the model for stepping: one random() and one searchsorted per step.
        mdp = garnet.mdp
        self._next_states = mdp.next_states.cpu().numpy()
        probs = mdp.probs.cpu().numpy()
        self._cum_probs = np.cumsum(probs, axis=-1)
        # Guard for u * total rounding up to the total: fall back to the last slot with mass.
        b = probs.shape[-1]
        self._last_slot = b - 1 - np.argmax(probs[..., ::-1] > 0, axis=-1)
        self._reward = mdp.reward.cpu().numpy()
        self._coords_f32 = garnet.coords.astype(np.float32)
        self._state: int | None = None

    # ------------------------------------------------------------------ model
    @property
    def mdp(self) -> TabularMDP:
        return self.garnet.mdp

    @property
    def coords(self) -> np.ndarray:
        return self.garnet.coords

    @property
    def expert_policy(self) -> Tensor:
        return self.garnet.expert_policy

    @property
    def state(self) -> int | None:
        """The current state index (``None`` before the first ``reset``)."""
        return self._state

    # ------------------------------------------------------------------ gym API
    def _obs(self, s: int) -> Any:
        if self.obs_type == "index":
            return np.int64(s)
        if self.obs_type == "coords":
            return self._coords_f32[s].copy()
        out = np.zeros(self.garnet.n_states, dtype=np.float32)
        out[s] = 1.0
        return out

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        n = self.garnet.n_states
        start = None if options is None else options.get("state")
        if start is None:
            s = int(self.np_random.integers(n))  # s_0 ~ rho, uniform (SPEC section 2)
        else:
            if isinstance(start, bool) or not isinstance(start, (int, np.integer)):
                raise ValueError(
                    f"options['state'] must be a state index in [0, {n}), got {start!r}"
                )
            s = int(start)
            if not 0 <= s < n:
                raise ValueError(f"options['state'] must be a state index in [0, {n}), got {s}")
        self._state = s
        return self._obs(s), {"state": s}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"{action} not in {self.action_space}")
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        s, a = self._state, int(action)
        cum = self._cum_probs[s, a]
        slot = int(np.searchsorted(cum, self.np_random.random() * cum[-1], side="right"))
        slot = min(slot, int(self._last_slot[s, a]))
        s_next = int(self._next_states[s, a, slot])
        reward = float(self._reward[s, a])
        self._state = s_next
        return self._obs(s_next), reward, False, False, {"state": s_next}
