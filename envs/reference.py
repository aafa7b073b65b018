"""Reference returns of the control tasks' experts, for the normalised score (SPEC section 10).

``(R - R_random) / (R_expert - R_random)``: 1 is the expert's level, 0 the uniform random
policy's. The experts are the stable-baselines3 agents of ``scripts/train_experts.py``; their
mean returns over 50 episodes are recorded in ``docs/experts/experts.json``, and copied here so
that an installed package knows them. The random policy's return is measured by each run on its
own evaluation seeds.
"""

from __future__ import annotations

__all__ = ["EXPERT_RETURNS", "MLP_TASK_DEFAULTS", "expert_return"]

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


MLP_TASK_DEFAULTS: dict[str, dict[str, object]] = {
    "CartPole-v1": {"activation": "tanh"},
    "MountainCar-v0": {"activation": "tanh", "normalize_obs": True},
    "LunarLander-v3": {"activation": "tanh", "normalize_obs": True},
}
"""Task id -> the settings an ``--score mlp`` run of ``python -m lfd_torch.train`` takes when their
flags are left out (``activation``, ``normalize_obs``; an explicit flag wins, and
``config.json`` records what the run used). Chosen on the control benchmark's seeds 0-4 and
confirmed on seeds 5-9 (docs/control.md), with RCAL's own steps at the warm start's rate
(``--rcal-lr 0.01``; the default rate's numbers are in docs/control.md). From one expert
episode, RCAL-MLP with tanh on standardised observations scored, on seeds 0-4 then 5-9:
LunarLander-v3 0.912 and 0.928 (ReLU on raw observations 0.543 and 0.615, behaviour cloning
0.517 and 0.438); MountainCar-v0 0.769 and 0.825 (ReLU 0.727 and 0.696, behaviour cloning 0.786
and 0.700). On CartPole-v1, tanh on raw observations scored 0.949 and 1.000 (ReLU 0.939 and
0.990), and from one episode with every 20th transition kept 0.687 and 0.673 (ReLU 0.522 and
0.030); standardising its observations lowered both. A task not listed takes ReLU on raw
observations."""
