"""Gymnasium environments of lfd_torch: Garnet MDPs (paper, Section V-B).

Importing this package registers ``lfd/Garnet-v0`` (episodes truncated after 100 steps by
default)::

    import gymnasium
    import lfd_torch.envs  # noqa: F401  (registers lfd/Garnet-v0)

    env = gymnasium.make("lfd/Garnet-v0", n_dims=2, obs_type="coords", max_episode_steps=50)
"""

from __future__ import annotations

import gymnasium

from lfd_torch.envs.garnet import Garnet, grid_coords, load_mdp_npz, make_garnet
from lfd_torch.envs.garnet_env import GarnetEnv

__all__ = ["Garnet", "GarnetEnv", "grid_coords", "load_mdp_npz", "make_garnet"]

GARNET_ID = "lfd/Garnet-v0"

# Guarded: re-registering an id makes gymnasium warn (e.g. after importlib.reload).
if GARNET_ID not in gymnasium.registry:
    gymnasium.register(
        id=GARNET_ID,
        entry_point="lfd_torch.envs.garnet_env:GarnetEnv",
        max_episode_steps=100,
    )
