"""TensorBoard view of a sweep: one run per (figure, algorithm), ``eval/T`` against H_E.

``tensorboard --logdir OUT/tensorboard`` then compares algorithms within a figure (the step axis
is H_E) and, in the HPARAMS tab, ranks (figure, algorithm) pairs by their mean T.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["write_tensorboard"]


def write_tensorboard(rows: Sequence[dict[str, Any]], out_dir: str | Path) -> Path:
    """From ``summarize`` rows: ``eval/T``, ``eval/std_A`` (and ``eval/T_policy`` /
    ``eval/T_mixture`` where present) at step H_E, plus hparams (figure, setting, d, algorithm)
    with ``hparam/T`` = the mean over H_E. The directory is rewritten from scratch each time, so
    it always matches ``summary.csv``."""
    from torch.utils.tensorboard import SummaryWriter

    root = Path(out_dir)
    if root.exists():
        shutil.rmtree(root)
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for r in rows:
        if r.get("mean_T") is not None:
            groups.setdefault((int(r["figure"]), str(r["algo"])), []).append(r)
    for (figure, algo), group in sorted(groups.items()):
        writer = SummaryWriter(str(root / f"fig{figure}" / algo))
        for r in sorted(group, key=lambda r: r["H_E"]):
            step = int(r["H_E"])
            writer.add_scalar("eval/T", float(r["mean_T"]), step)
            writer.add_scalar("eval/std_A", float(r["std_A"]), step)
            for key in ("T_policy", "T_mixture"):
                value = r.get(f"mean_{key}")
                if value not in (None, ""):
                    writer.add_scalar(f"eval/{key}", float(value), step)
        mean_t = sum(float(r["mean_T"]) for r in group) / len(group)
        first = group[0]
        writer.add_hparams(
            {
                "figure": figure,
                "setting": int(first.get("setting") or 0),
                "d": int(first.get("d") or 0),
                "algo": algo,
            },
            {"hparam/T": mean_t},
            run_name=".",
        )
        writer.close()
    return root
