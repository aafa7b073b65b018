"""Why does DQN not recover the expert from neural CSI's reward on CartPole? A diagnostic.

From a CSI run directory (``python -m lfd_torch.train --env CartPole-v1 --algo csi --score mlp
--no-reoptimise --out RUN ...``) it trains stable-baselines3's DQN (rl-zoo3's hyperparameters,
the run's discount) on one of two rewards and prints the agent's true return over held-out
evaluation seeds:

- ``head``: the run's ``reward.pt``, as ``--reoptimise`` does;
- ``jstar``: the exact inverse Bellman image of step 1's Q-network (``score.pt``), computed on
  every transition the agent makes: ``r = Q(s, a) - gamma (1 - terminated) max_b Q(s', b)``
  (:class:`lfd_torch.rewards.InverseBellmanReward`, CSI's default exact head).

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

import gymnasium as gym
import torch


def main() -> None:
    from lfd_torch import train
    from lfd_torch.rewards import InverseBellmanReward, load_reward, reoptimise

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
    rewards = {
        "head": load_reward(args.run / "reward.pt"),
        "jstar": InverseBellmanReward(score, cfg.gamma),
    }
    for kind in args.rewards:
        start = time.perf_counter()
        agent = reoptimise(
            lambda: gym.make(cfg.env),
            rewards[kind],
            task=cfg.env,
            steps=args.rl_steps,
            gamma=cfg.gamma,
            seed=cfg.seed,
        )
        seconds = time.perf_counter() - start
        returns = train.rollout_returns(
            gym.make(cfg.env),
            lambda obs, agent=agent: int(agent.predict(obs, deterministic=True)[0]),
            args.eval_episodes,
            train.eval_seed(cfg),
        )
        steps = "rl-zoo3's" if args.rl_steps is None else str(args.rl_steps)
        print(
            f"{kind}: true return {returns.mean():.1f} ± {returns.std():.1f} over "
            f"{args.eval_episodes} held-out episodes ({steps} DQN steps, {seconds:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
