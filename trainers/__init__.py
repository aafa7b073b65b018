"""Learners of lfd_torch, one algorithm a file over :class:`lfd_torch.trainers.base.Trainer`."""

from lfd_torch.trainers.base import (
    Batch,
    FitResult,
    GradientTrainer,
    NormalizedSubgradient,
    Trainer,
    seed_everything,
)
from lfd_torch.trainers.classif import ClassifTrainer
from lfd_torch.trainers.constraints import (
    L1Sparsity,
    L2Reward,
    RewardConstraint,
    StateOnlyPairReward,
    StateOnlyReward,
    implied_reward,
)
from lfd_torch.trainers.csi import CSITrainer, MLPHead, RegressionHead, RidgeHead, TreeHead
from lfd_torch.trainers.mmp import MMPTrainer
from lfd_torch.trainers.mwal import MWALTrainer
from lfd_torch.trainers.proj import ProjTrainer
from lfd_torch.trainers.rcal import BoostedRCALTrainer, RCALTrainer
from lfd_torch.trainers.scirl import SCIRLScore, SCIRLTrainer
from lfd_torch.trainers.tree import TreeScore, TreeTrainer

__all__ = [
    "Batch",
    "FitResult",
    "NormalizedSubgradient",
    "Trainer",
    "GradientTrainer",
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
    "StateOnlyPairReward",
    "implied_reward",
]
