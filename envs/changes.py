"""Changed dynamics for a Gymnasium task: the target of a reward-transfer run on an env without
a model (``python -m lfd_torch.train --transfer-env-kwargs JSON``).

A change is a JSON object of names and values. A name the env's constructor takes is passed to
``gymnasium.make``; any other name must be a numeric attribute the env already has (CartPole's
``length``, ``force_mag``, ``masspole``, ...), set on ``env.unwrapped`` after it is made. An env
whose attributes derive from others has them re-derived (:data:`DERIVED`): CartPole's
``total_mass`` and ``polemass_length`` follow ``masscart``, ``masspole`` and ``length``, and
cannot be set themselves. Every fault is a ``ValueError`` that names the key and what would do::

    env = make_changed_env("CartPole-v1", {"length": 1.0})  # a pole twice as long
"""

from __future__ import annotations

import inspect
import math
import numbers
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["DERIVED", "NOT_DYNAMICS", "make_changed_env", "numeric_attributes"]


def _cartpole(env: Any) -> None:
    env.total_mass = env.masspole + env.masscart
    env.polemass_length = env.masspole * env.length


# constructor arguments that change the task's reward, its termination or its spaces rather
# than its dynamics: a transfer target keeps the source's reward and interface
NOT_DYNAMICS: dict[str, tuple[str, ...]] = {
    "CartPoleEnv": ("sutton_barto_reward", "render_mode"),
    "MountainCarEnv": ("goal_velocity", "render_mode"),
    "LunarLander": ("continuous", "render_mode"),
    "AcrobotEnv": ("render_mode",),
}

DERIVED: dict[str, tuple[tuple[str, ...], Callable[[Any], None]]] = {
    # class name -> (attributes derived from others, the function that re-derives them)
    "CartPoleEnv": (("total_mass", "polemass_length"), _cartpole),
}


def numeric_attributes(env: Any) -> list[str]:
    """The names of ``env.unwrapped``'s numeric (non-bool) instance attributes, sorted."""
    base = env.unwrapped
    return sorted(
        k
        for k, v in vars(base).items()
        if isinstance(v, numbers.Real) and not isinstance(v, bool) and not k.startswith("_")
    )


def _constructor_arguments(cls: type) -> set[str]:
    """The named parameters of ``cls``'s constructor (not ``*args`` / ``**kwargs``)."""
    try:
        params = inspect.signature(cls).parameters.values()
    except (TypeError, ValueError):
        return set()
    return {p.name for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}


def make_changed_env(env_id: str, changes: Mapping[str, Any], **make_kwargs: Any) -> Any:
    """``gymnasium.make(env_id, **make_kwargs)`` with ``changes`` applied (module docstring)."""
    import gymnasium as gym

    if not isinstance(changes, Mapping) or not changes:
        raise ValueError("a change of dynamics is a non-empty JSON object of names and values")
    env = gym.make(env_id, **make_kwargs)
    base = env.unwrapped
    not_dynamics = [k for k in changes if k in NOT_DYNAMICS.get(type(base).__name__, ())]
    if not_dynamics:
        env.close()
        raise ValueError(
            f"{', '.join(not_dynamics)} changes {env_id}'s reward, termination or spaces, not "
            "its dynamics; a transfer target keeps the source's reward (change a physical "
            "constant instead, e.g. CartPole's length)"
        )
    params = _constructor_arguments(type(base))
    made = {k: v for k, v in changes.items() if k in params}  # constructor arguments: any value
    if made:  # made again with them (gym.make raises for a value the env refuses)
        env.close()
        env = gym.make(env_id, **{**make_kwargs, **made})
        base = env.unwrapped
    rest = {k: v for k, v in changes.items() if k not in made}
    if rest and hasattr(base, "P"):
        env.close()
        raise ValueError(
            f"{env_id} builds its transition table P when it is made, so setting "
            f"{', '.join(rest)} would change nothing; change it through constructor arguments "
            f"({', '.join(sorted(params)) or 'it takes none'})"
        )
    derived, rederive = DERIVED.get(type(base).__name__, ((), None))
    settable = [a for a in numeric_attributes(env) if a not in derived]
    for key, value in rest.items():
        problem = None
        if key in derived:
            problem = (
                f"{key} of {type(base).__name__} is derived from other attributes; change those "
                "instead"
            )
        elif key not in settable:
            problem = f"{env_id} has no numeric attribute or constructor argument {key!r}"
        elif isinstance(value, bool) or not isinstance(value, numbers.Real):
            problem = f"{key}: an attribute takes a number, got {value!r}"
        elif not math.isfinite(value):
            problem = f"{key}: an attribute takes a finite number, got {value}"
        elif isinstance(getattr(base, key), numbers.Integral) and not float(value).is_integer():
            problem = f"{key}: an integer attribute, got {value}"
        if problem is not None:
            env.close()
            raise ValueError(
                f"{problem} (attributes: {', '.join(settable) or 'none'}; constructor "
                f"arguments: {', '.join(sorted(params)) or 'none'})"
            )
        old = getattr(base, key)
        setattr(base, key, float(value) if isinstance(old, float) else int(float(value)))
    if rederive is not None:
        rederive(base)
    return env
