"""Why does DQN not recover the expert from neural CSI's reward on CartPole? A diagnostic.

From a CSI run directory (``python -m lfd_torch.train --env CartPole-v1 --algo csi --score mlp
--no-reoptimise --out RUN ...``) it trains stable-baselines3's DQN (rl-zoo3's hyperparameters,
the run's discount) on one of two rewards and prints the agent's true return over held-out
evaluation seeds:

- ``head``: CSI's step-2 reward network (``reward.pt``), as ``--reoptimise`` does;
- ``jstar``: the exact inverse Bellman image of step 1's Q-network (``score.pt``), computed on
  every transition the agent makes: ``r = Q(s, a) - gamma (1 - terminated) max_b Q(s', b)``.

By Theorem 2 the optimal policy of ``jstar`` is the step-1 policy (the IL policy, which returns
500 on CartPole): if DQN recovers it from ``jstar`` but not from ``head``, the regression of
step 2 is what loses the expert; if it fails on both, the re-optimisation is.

    python scripts/diagnose_csi_reward.py RUN --rewards head jstar [--rl-steps N]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch


class JStarReward(gym.Wrapper):
    """The env's reward replaced by ``Q(s, a) - gamma (1 - terminated) max_b Q(s', b)``."""

    def __init__(self, env: gym.Env, q: Any, gamma: float) -> None:
        super().__init__(env)
        self.q, self.gamma, self.obs = q, gamma, None

    def _scores(self, obs: Any) -> torch.Tensor:
        with torch.no_grad():
            return self.q(torch.as_tensor(np.asarray(obs)).reshape(1, -1).double())[0]

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, true_reward, terminated, truncated, info = self.env.step(action)
        q_sa = float(self._scores(self.obs)[int(action)])
        nxt = 0.0 if terminated else float(self._scores(obs).max())
        self.obs = obs
        return (
            obs,
            q_sa - self.gamma * nxt,
            terminated,
            truncated,
            {
                **info,
                "true_reward": true_reward,
            },
        )


def main() -> None:
    from stable_baselines3 import DQN

    from lfd_torch import train
    from lfd_torch.rewards import DQN_HYPERPARAMS, LearnedReward, RewardNetwork

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("--rewards", nargs="+", default=["head", "jstar"], choices=["head", "jstar"])
    p.add_argument("--rl-steps", type=int, default=None)
    p.add_argument("--eval-episodes", type=int, default=20)
    args = p.parse_args()
    values = json.loads((args.run / "config.json").read_text())
    cfg = train.TrainConfig(**{**values, "out": None, "force": False})
    problem = train.make_problem(cfg)
    score = train.make_score(cfg, train.make_features(cfg, problem), problem.n_actions)
    score.load_state_dict(torch.load(args.run / "score.pt", weights_only=True))
    score.eval()
    head = RewardNetwork.load(args.run / "reward.pt")
    for kind in args.rewards:
        env = gym.make(cfg.env)
        wrapped = LearnedReward(env, head) if kind == "head" else JStarReward(env, score, cfg.gamma)
        hp = dict(DQN_HYPERPARAMS[cfg.env])
        steps = int(hp.pop("n_timesteps")) if args.rl_steps is None else args.rl_steps
        hp.pop("n_timesteps", None)
        net_arch = hp.pop("net_arch")
        hp["gamma"] = cfg.gamma
        wrapped.reset(seed=cfg.seed)
        start = time.perf_counter()
        agent = DQN(
            "MlpPolicy",
            wrapped,
            seed=cfg.seed,
            verbose=0,
            device="cpu",
            policy_kwargs={"net_arch": net_arch},
            **hp,
        )
        agent.learn(total_timesteps=steps)
        seconds = time.perf_counter() - start
        returns = train.rollout_returns(
            gym.make(cfg.env),
            lambda obs, agent=agent: int(agent.predict(obs, deterministic=True)[0]),
            args.eval_episodes,
            train.eval_seed(cfg),
        )
        print(
            f"{kind}: true return {returns.mean():.1f} ± {returns.std():.1f} over "
            f"{args.eval_episodes} held-out episodes ({steps} DQN steps, {seconds:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
