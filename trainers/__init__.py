"""Learners of lfd_torch, one algorithm a file over :class:`trainers.base.Trainer`."""

from trainers.base import Batch, FitResult, NormalizedSubgradient, Trainer, seed_everything
from trainers.classif import ClassifTrainer
from trainers.constraints import (
    L1Sparsity,
    L2Reward,
    RewardConstraint,
    StateOnlyReward,
    implied_reward,
)
from trainers.rcal import RCALTrainer
from trainers.tree import TreeScore, TreeTrainer

__all__ = [
    "Batch",
    "FitResult",
    "NormalizedSubgradient",
    "Trainer",
    "seed_everything",
    "ClassifTrainer",
    "RCALTrainer",
    "TreeTrainer",
    "TreeScore",
    "RewardConstraint",
    "L1Sparsity",
    "L2Reward",
    "StateOnlyReward",
    "implied_reward",
]
