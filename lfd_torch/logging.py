"""TensorBoard logging: tag names (grouped by prefix, CleanRL style), scalars and hparams."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

__all__ = ["TAGS", "RunLogger"]

# The tags lfd_torch writes, and what each means (tests/test_readme.py keeps the table of
# docs/cli.md equal to this).
TAGS: dict[str, str] = {
    "loss/total": "training objective: data term + weighted constraints",
    "loss/margin": "large-margin classification loss on the expert pairs D_CE",
    "loss/constraint": "weighted sum of the reward constraints (RCAL: lambda * mean |J*Q|)",
    "loss/constraint/{name}": "one constraint's weighted penalty (e.g. l1_sparsity)",
    "train/expert_accuracy": "probability that the greedy policy picks the expert's action on D_E",
    "train/grad_norm": "norm of the (sub)gradient of the objective",
    "train/feature_gap": (
        "trajectory matching: the norm of mu_E - mu for the current output, per MDP solve"
    ),
    "train/iterate_gap": (
        "trajectory matching: the norm of mu_E - mu for the iteration's own policy"
    ),
    "eval/T": (
        "the paper's criterion T on the true model (lower is better; "
        "IRL: of the re-optimised reward)"
    ),
    "eval/T_policy": "CSI / SCIRL: T of the greedy policy of the score function",
    "eval/T_mixture": (
        "Proj / MWAL: T of the mixture (one iterate drawn per episode with the algorithm's weights)"
    ),
    "eval/T_solver": (
        "MMP: T of the greedy policy of its last solve "
        "(the setting's solver: LSPI without the model)"
    ),
    "eval/T_mixture_stationary": (
        "Proj / MWAL: T of the state-wise average of the iterates (the policy in `policy.npy`)"
    ),
}


class RunLogger:
    """A thin wrapper over ``torch.utils.tensorboard.SummaryWriter`` (created lazily).

    ``logdir=None`` makes every call a no-op, so trainers log unconditionally.
    """

    def __init__(self, logdir: str | os.PathLike[str] | None) -> None:
        self.logdir = None if logdir is None else os.fspath(logdir)
        self._writer: Any = None

    @property
    def enabled(self) -> bool:
        """Whether anything is written: work done only to be logged (the trainers' mid-training
        evaluations) is skipped when not. A subclass that records in memory without a
        ``logdir`` should return True here."""
        return self.logdir is not None

    @property
    def writer(self) -> Any:
        if self._writer is None and self.logdir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(self.logdir)
        return self._writer

    def scalar(self, tag: str, value: float, step: int) -> None:
        if self.writer is not None:
            self.writer.add_scalar(tag, float(value), step)

    def scalars(self, values: Mapping[str, float], step: int) -> None:
        for tag, value in values.items():
            self.scalar(tag, value, step)

    def hparams(self, config: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        """hparams with a non-empty metric dict (stable-baselines3's habit), so TensorBoard's
        HPARAMS tab can rank runs by T."""
        if self.writer is None:
            return
        if not metrics:
            raise ValueError("hparams need at least one metric (e.g. {'hparam/T': T})")
        flat = {
            k: v if isinstance(v, int | float | str | bool) else json.dumps(v)
            for k, v in config.items()
            if v is not None
        }
        self.writer.add_hparams(flat, dict(metrics), run_name=".")

    def close(self) -> None:
        if self._writer is not None:
            self._writer.flush()
            self._writer.close()
            self._writer = None
