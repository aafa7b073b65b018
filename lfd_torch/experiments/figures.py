"""The paper's experiment (Section V; SPEC section 8): figures, settings, algorithms, presets."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "FigureSpec",
    "FIGURES",
    "ALGORITHMS",
    "EXTRA_ALGORITHMS",
    "CONSTRAINABLE",
    "Sweep",
    "PRESETS",
    "algorithm_overrides",
    "constrained_lines",
    "TRANSFER_FIGURES",
    "TRANSFER_SEED_OFFSET",
    "TRANSFER_GAMMA",
]


@dataclass(frozen=True)
class FigureSpec:
    """One figure of the paper: a setting (dynamics known or not, basis) and a Garnet size."""

    number: int
    setting: int
    d: int
    known_dynamics: bool
    basis: str  # "tabular" | "rbf"


FIGURES: dict[int, FigureSpec] = {
    6: FigureSpec(6, 1, 3, True, "tabular"),
    7: FigureSpec(7, 1, 2, True, "tabular"),
    8: FigureSpec(8, 2, 2, False, "tabular"),
    9: FigureSpec(9, 3, 2, True, "rbf"),
    10: FigureSpec(10, 4, 2, False, "rbf"),
}

# SPEC section 8 decision: RCAL = boosted RCAL (the first step of the paper's nonparametric CSI),
# CSI reuses it with J* (known dynamics) or a regression tree (unknown); RCAL-linear is the extra
# line over the setting's basis. Classif, SCIRL, Proj, MWAL, MMP use the setting's basis; Tree the
# coordinates.
ALGORITHMS: tuple[str, ...] = (
    "Classif",
    "Tree",
    "RCAL",
    "RCAL-linear",
    "CSI",
    "SCIRL",
    "Proj",
    "MWAL",
    "MMP",
)


# lines a sweep may add (--algorithms, --constraints), not in the paper's figures: CSI over
# linear RCAL's score function (the head as CSI's), and CSI with the value head (the state
# reward max_a Q, docs/reward_priors.md) over boosted or linear RCAL
EXTRA_ALGORITHMS: tuple[str, ...] = ("CSI-linear", "CSI-value", "CSI-linear-value")

# the RCAL-family lines a reward prior can be added to: "CSI+state-only", "RCAL-linear+l2:1"
CONSTRAINABLE: tuple[str, ...] = (
    "RCAL",
    "RCAL-linear",
    "CSI",
    "CSI-linear",
    "CSI-value",
    "CSI-linear-value",
)


def constrained_lines(constraints: tuple[str, ...]) -> tuple[str, ...]:
    """The lines ``--constraints`` adds: CSI (boosted) and CSI-linear, each with every prior of
    ``constraints`` (``NAME[:WEIGHT]``, as ``python -m lfd_torch.train --constraint``)."""
    return tuple(f"{base}+{c}" for c in constraints for base in ("CSI", "CSI-linear"))


def algorithm_overrides(name: str, fig: FigureSpec) -> dict[str, Any]:
    """The ``TrainConfig`` fields that make ``name`` in figure ``fig``: a paper algorithm, an
    extra line, or an RCAL-family line with reward priors, ``BASE+PRIOR[+PRIOR...]`` where
    a prior is ``NAME[:WEIGHT]`` of ``--constraint`` (``CSI+state-only``: CSI whose RCAL step
    carries the state-only prior at its default weight)."""
    base, *priors = name.split("+")
    if priors:
        if base not in CONSTRAINABLE:
            raise ValueError(
                f"{name}: a reward prior goes on an RCAL-family line ({', '.join(CONSTRAINABLE)}),"
                f" not on {base}"
            )
        if not all(priors):
            raise ValueError(f"{name}: an empty prior between '+' signs")
        from lfd_torch.train import TrainConfig, UsageError, parse_constraints

        try:  # the names and weights, as the CLI's --constraint checks them
            parse_constraints(TrainConfig(constraint=list(priors)), build=False)
        except UsageError as err:
            raise ValueError(f"{name}: {err}") from None
        return {**algorithm_overrides(base, fig), "constraint": list(priors)}
    basis = {"features": fig.basis, "known_dynamics": fig.known_dynamics}
    table: dict[str, dict[str, Any]] = {
        "Classif": {"algo": "classif", "score": "linear"},
        "Tree": {"algo": "tree"},
        "RCAL": {"algo": "rcal", "score": "boosted"},
        "RCAL-linear": {"algo": "rcal", "score": "linear"},
        "CSI": {
            "algo": "csi",
            "csi_score": "rcal",
            "score": "boosted",
            "csi_head": "exact" if fig.known_dynamics else "tree",
        },
        "CSI-linear": {
            "algo": "csi",
            "csi_score": "rcal",
            "score": "linear",
            "csi_head": "exact" if fig.known_dynamics else "tree",
        },
        "CSI-value": {"algo": "csi", "csi_score": "rcal", "score": "boosted", "csi_head": "value"},
        "CSI-linear-value": {
            "algo": "csi",
            "csi_score": "rcal",
            "score": "linear",
            "csi_head": "value",
        },
        "SCIRL": {"algo": "scirl"},
        "Proj": {"algo": "proj"},
        "MWAL": {"algo": "mwal"},
        "MMP": {"algo": "mmp"},
    }
    if name not in table:
        known = ", ".join((*ALGORITHMS, *EXTRA_ALGORITHMS))
        raise ValueError(
            f"unknown algorithm {name!r}; choose from {known}, or BASE+PRIOR with BASE one of "
            f"{', '.join(CONSTRAINABLE)}"
        )
    return {**basis, **table[name]}


@dataclass(frozen=True)
class Sweep:
    """Everything a sweep's numbers depend on (its hash names the results)."""

    figures: tuple[int, ...] = (6, 7, 8, 9, 10)
    algorithms: tuple[str, ...] = ALGORITHMS
    h_grid: tuple[int, ...] = (5, 10, 20, 50, 100, 200)
    n_garnets: int = 100
    n_datasets: int = 10
    l_e: int = 5
    l_ne: int = 200
    h_ne: int = 5
    gamma: float = 0.9
    steps: int = 300  # optimisation steps of the gradient learners
    boost_steps: int = 100  # boosting rounds of boosted RCAL (and CSI's step 1)
    solver_iterations: int = 10  # MDP solves of Proj, MWAL, MMP
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)
    # figures of the same d draw the same (D_E, D_NE) on a Garnet (SPEC is silent; off: each
    # figure draws its own, as the committed paper run did)
    shared_data: bool = False
    # max depth of boosted RCAL's regression trees (RCAL and CSI's step 1); SPEC is silent, 6 is
    # the first paper run's; "auto" is boost_depth_rule's (scripts/diagnose_boost_depth.py)
    boost_depth: int | str = 6
    # every record also scores the run's output on two changed Garnets (docs/spec.md section 9):
    # T_transfer on the successors of Garnet p + TRANSFER_SEED_OFFSET, T_gamma with the discount
    # TRANSFER_GAMMA; an IL policy is used as it is, an IRL reward re-optimised exactly there
    transfer: bool = False

    def to_json(self) -> dict[str, Any]:
        out = json.loads(json.dumps(dataclasses.asdict(self)))
        # fields added after the paper run are left out at their default, so that a sweep
        # that does not use them keeps its hash (and its records stay resumable)
        for name in _LATER_FIELDS:
            if out[name] == _DEFAULTS[name]:
                del out[name]
        return out

    def config_hash(self) -> str:
        blob = json.dumps(self.to_json(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def validate(self) -> Sweep:
        bad = [f for f in self.figures if f not in FIGURES]
        if bad:
            raise ValueError(f"unknown figures {bad}; choose from {sorted(FIGURES)}")
        for name in self.algorithms:
            algorithm_overrides(name, FIGURES[7])
        if min(self.n_garnets, self.n_datasets, self.l_e, self.l_ne, self.h_ne) < 1:
            raise ValueError("n_garnets, n_datasets, L_E, L_NE and H_NE must be >= 1")
        if self.boost_depth != "auto" and (
            not isinstance(self.boost_depth, int) or self.boost_depth < 1
        ):
            raise ValueError(f"boost_depth must be 'auto' or >= 1, got {self.boost_depth!r}")
        if not self.h_grid or min(self.h_grid) < 2:
            raise ValueError("every H_E must be >= 2 (LSTD-mu pairs consecutive expert steps)")
        return self


_LATER_FIELDS = ("shared_data", "boost_depth", "transfer")
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(Sweep) if f.name in _LATER_FIELDS}


def boost_depth_rule(n_states: int, n_actions: int) -> int:
    """Boosted RCAL's tree depth under ``boost_depth="auto"``: enough leaves for one in two of
    the ``S x A`` boosting points (all of them with the model; without it, at most that many),
    ``ceil(log2(S A / 2))``: 8 at d = 2 (500 points), 12 at d = 3 (5,000). Validated on
    Garnets 1000-1003 (docs/reproduction.md, "Boosted RCAL's tree depth")."""
    return max(1, math.ceil(math.log2(n_states * n_actions / 2)))


def resolved_boost_depth(sweep: Sweep, fig: FigureSpec, n_actions: int = 5) -> int:
    """The depth a figure's boosted RCAL runs with: the sweep's, or the rule's for "auto"."""
    if sweep.boost_depth == "auto":
        return boost_depth_rule(10**fig.d, n_actions)
    return int(sweep.boost_depth)


# --figure transfer: the protocol of settings 1 and 2 at d = 2 (figures 7 and 8) with the transfer
# scores; the target Garnet of Garnet p is p + TRANSFER_SEED_OFFSET (docs/spec.md section 9), the
# second target keeps the dynamics and discounts with TRANSFER_GAMMA
TRANSFER_FIGURES: tuple[int, ...] = (7, 8)
TRANSFER_SEED_OFFSET = 10_000
TRANSFER_GAMMA = 0.99


PRESETS: dict[str, dict[str, Any]] = {
    # the paper's protocol, corrected: 100 Garnets x 10 data-set pairs per H_E value; the
    # figures of one d share their data sets, the tree depth follows boost_depth_rule, and the
    # state-only prior's CSI lines are drawn beside the paper's algorithms
    "paper": {
        "shared_data": True,
        "boost_depth": "auto",
        "algorithms": ALGORITHMS + ("CSI+state-only", "CSI-linear+state-only"),
    },
    # the first paper run (docs/figures/paper-v1): each figure draws its own data sets, depth 6
    "paper-v1": {},
    # a first look in minutes: a few Garnets and data sets, a short grid, shorter optimisations
    # (the paper preset's choices: shared data, the depth rule, the state-only lines)
    "quick": {
        "n_garnets": 2,
        "n_datasets": 2,
        "h_grid": (5, 20, 50),
        "steps": 100,
        "boost_steps": 30,
        "shared_data": True,
        "boost_depth": "auto",
        "algorithms": ALGORITHMS + ("CSI+state-only", "CSI-linear+state-only"),
    },
}
