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
from trainers.csi import CSITrainer, MLPHead, RegressionHead, RidgeHead, TreeHead
from trainers.mmp import MMPTrainer
from trainers.mwal import MWALTrainer
from trainers.proj import ProjTrainer
from trainers.rcal import BoostedRCALTrainer, RCALTrainer
from trainers.scirl import SCIRLScore, SCIRLTrainer
from trainers.tree import TreeScore, TreeTrainer

__all__ = [
    "Batch",
    "FitResult",
    "NormalizedSubgradient",
    "Trainer",
    "seed_everything",
    "ClassifTrainer",
    "RCALTrainer",
    "BoostedRCALTrainer",
    "CSITrainer",
    "RegressionHead",
    "RidgeHead",
    "TreeHead",
    "MLPHead",
    "SCIRLTrainer",
    "SCIRLScore",
    "ProjTrainer",
    "MWALTrainer",
    "MMPTrainer",
    "TreeTrainer",
    "TreeScore",
    "RewardConstraint",
    "L1Sparsity",
    "L2Reward",
    "StateOnlyReward",
    "implied_reward",
]
