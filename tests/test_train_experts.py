"""scripts/train_experts.py's regenerate commands: one per (seed, episodes, algorithm) group of
the recorded tasks, ``--tasks`` unless it is all four, ``--algo`` where a task's is not its own."""

from __future__ import annotations

from pathlib import Path

import pytest
from script_loader import load_script

pytest.importorskip("stable_baselines3")
pytest.importorskip("yaml")
experts = load_script("train_experts")
BASE = "python scripts/train_experts.py"


def record(**algos: str) -> dict:
    own = {t: s.algo.upper() for t, s in experts.TASKS.items()}
    tasks = {
        t: {"algo": algos.get(t.split("-")[0], a), "seed": 0, "episodes": 50}
        for t, a in own.items()
    }
    return {"tasks": tasks}


def test_the_shipped_set_is_one_command_without_tasks_or_algo() -> None:
    assert experts.regenerate(record(), Path("docs/experts")) == (
        f"{BASE} --seed 0 --episodes 50 --out docs/experts"
    )


def test_one_task_of_another_algorithm_is_its_own_command() -> None:
    rec = record(CartPole="PPO")
    want = [
        f"{BASE} --seed 0 --episodes 50 --out D --tasks CartPole-v1 --algo ppo",
        f"{BASE} --seed 0 --episodes 50 --out D --tasks Acrobot-v1 MountainCar-v0 LunarLander-v3",
    ]
    assert sorted(experts.regenerate(rec, Path("D")).splitlines()) == sorted(want)
    alone = {"tasks": {"CartPole-v1": rec["tasks"]["CartPole-v1"]}}
    assert experts.regenerate(alone, Path("D")) == want[0]
