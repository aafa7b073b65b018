"""Reference returns of the control tasks' experts, for the normalised score (SPEC section 10).

``(R - R_random) / (R_expert - R_random)``: 1 is the expert's level, 0 the uniform random
policy's. The experts are the stable-baselines3 agents of ``scripts/train_experts.py``; their
mean returns over 50 episodes are recorded in ``docs/experts/experts.json``, and copied here so
that an installed package knows them. The random policy's return is measured by each run on its
own evaluation seeds.
"""

from __future__ import annotations

__all__ = ["EXPERT_RETURNS", "expert_return"]

EXPERT_RETURNS: dict[str, float] = {
    "CartPole-v1": 500.0,
    "Acrobot-v1": -73.02,
    "MountainCar-v0": -105.26,
    "LunarLander-v3": 252.75,
}
"""Task id -> the expert's mean undiscounted return."""


def expert_return(env_id: str) -> float | None:
    """The expert's mean return on ``env_id``, or None for a task without a reference."""
    return EXPERT_RETURNS.get(env_id)
