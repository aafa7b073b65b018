"""The paper's Section V as one command: ``python -m lfd_torch.experiments`` (application layer)."""

from lfd_torch.experiments.figures import ALGORITHMS, FIGURES, PRESETS, FigureSpec, Sweep
from lfd_torch.experiments.runner import ResultStore, SweepMismatch, Unit, run_sweep, run_unit

__all__ = [
    "ALGORITHMS",
    "FIGURES",
    "PRESETS",
    "FigureSpec",
    "Sweep",
    "ResultStore",
    "SweepMismatch",
    "Unit",
    "run_sweep",
    "run_unit",
]
