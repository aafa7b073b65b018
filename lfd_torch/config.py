"""The command line of ``python -m lfd_torch.train``: :class:`TrainConfig` (every field a flag)
and its parser. It imports neither torch nor numpy, so that ``--help`` and a misspelt flag are
answered at once; :mod:`lfd_torch.train` re-exports everything here."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, NoReturn, get_args

__all__ = [
    "GARNET_ENV",
    "ALGOS",
    "TRAJECTORY_MATCHING",
    "TrainConfig",
    "UsageError",
    "build_parser",
    "parse_config",
]

GARNET_ENV = "lfd/Garnet-v0"
# the choice fields' types: the parser's choices and mypy's checks come from them
Algo = Literal["classif", "tree", "rcal", "csi", "scirl", "proj", "mwal", "mmp"]
FeaturesName = Literal["tabular", "rbf", "coords"]
ScoreName = Literal["linear", "mlp", "boosted"]
CSIScore = Literal["classif", "rcal"]
CSIHead = Literal["exact", "ridge", "tree", "mlp", "value"]
ExpertMu = Literal["lstd", "monte-carlo"]
RewardFeaturesName = Literal["state", "state-action"]
Optimizer = Literal["subgradient", "adam"]
Activation = Literal["relu", "tanh", "elu", "gelu", "silu"]
ALGOS: tuple[str, ...] = get_args(Algo)
TRAJECTORY_MATCHING = ("proj", "mwal", "mmp")


def _f(default: Any, help: str, **extra: Any) -> Any:
    """A config field with its CLI help (and optional ``choices``)."""
    return field(default=default, metadata={"help": help, **extra})


@dataclass
class TrainConfig:
    """Everything a run depends on; every field is a flag (``n_dims`` -> ``--n-dims``)."""

    algo: Algo = _f("rcal", "learner", choices=ALGOS)
    env: str = _f(GARNET_ENV, "Gymnasium env id (another id needs --demos)")
    env_kwargs: str = _f(
        "", "JSON keyword arguments of gym.make for --env, e.g. '{\"is_slippery\": false}'"
    )
    n_dims: int = _f(2, "Garnet grid dimension d (N_S = 10^d)")
    garnet_seed: int = _f(0, "seed naming the Garnet MDP")
    gamma: float = _f(0.9, "discount (SPEC decision: 0.9)")
    features: FeaturesName = _f(
        "tabular", "state basis (coords: raw coordinates)", choices=get_args(FeaturesName)
    )
    score: ScoreName = _f(
        "linear",
        "score function (boosted: RCAL's regression-tree ensemble)",
        choices=get_args(ScoreName),
    )
    hidden: str = _f("64,64", "MLP hidden widths, comma separated")
    activation: Activation | None = _f(
        None,
        "MLP hidden-layer activation (default: the task's setting for --score mlp, "
        "lfd_torch.envs.reference.MLP_TASK_DEFAULTS; else relu)",
        choices=get_args(Activation),
    )
    known_dynamics: bool = _f(True, "the learner sees the model (else only samples D_NE)")
    normalize_obs: bool | None = _f(
        None,
        "standardise vector observations with D_R's mean and std (default: the task's setting "
        "for --score mlp, lfd_torch.envs.reference.MLP_TASK_DEFAULTS; else off)",
    )
    expert_trajectories: int = _f(5, "L_E: expert trajectories")
    expert_horizon: int = _f(50, "H_E: transitions per expert trajectory")
    nonexpert_trajectories: int = _f(200, "L_NE: random-policy trajectories")
    nonexpert_horizon: int = _f(5, "H_NE: transitions per random trajectory")
    lam: float | None = _f(
        None,
        "RCAL's lambda on mean |J*Q| (default: 0.1, the paper's, for linear and boosted scores; "
        "0.01 for --score mlp)",
    )
    constraint: list[str] = field(
        default_factory=list,
        metadata={
            "help": "a reward prior added to RCAL (and CSI's RCAL step) as NAME[:WEIGHT], "
            "repeatable: l1 (RCAL's own: l1:W is --lam W), state-only (weight 10 when left "
            "out), state-only-pairs (10), l2 (1), or module:Class for a RewardConstraint of "
            "your own (1)"
        },
    )
    csi_score: CSIScore = _f("rcal", "CSI step 1: the score learner", choices=get_args(CSIScore))
    csi_head: CSIHead | None = _f(
        None,
        "CSI step 2 (default: exact with known dynamics, else ridge); value is the state reward "
        "R(s) = max_a Q(s, a) (docs/reward_priors.md measures its transfer)",
        choices=get_args(CSIHead),
    )
    csi_heuristic: bool = _f(True, "CSI: add the authors' samples for non-expert actions")
    expert_mu: ExpertMu = _f(
        "lstd",
        "the expert's feature expectations of SCIRL, Proj, MWAL and MMP: LSTD-mu on D_E or "
        "Monte-Carlo sums",
        choices=get_args(ExpertMu),
    )
    reward_features: RewardFeaturesName = _f(
        "state",
        "reward features xi of SCIRL and trajectory matching",
        choices=get_args(RewardFeaturesName),
    )
    boost_depth: int = _f(6, "max depth of each regression tree of boosted RCAL")
    solver_iterations: int = _f(10, "MDP solves of Proj, MWAL and MMP (paper: 10)")
    lspi_ridge: float = _f(1e-2, "ridge of LSPI, the solver of Proj/MWAL/MMP without the model")
    steps: int | None = _f(
        None, "optimisation steps (default: 300, for linear and --score mlp alike)"
    )
    optimizer: Optimizer | None = _f(
        None,
        "optimiser (default: subgradient, the authors' normalised schedule, for linear scores; "
        "adam for --score mlp)",
        choices=get_args(Optimizer),
    )
    lr: float | None = _f(None, "step scale (subgradient: 3) or learning rate (adam: 1e-2)")
    rcal_lr: float | None = _f(
        None,
        "Adam's learning rate of RCAL's own steps after its Classif warm start (default: a "
        "tenth of --lr, 1e-3 for Adam's default; the subgradient takes --lr in both phases, and "
        "runs without RCAL's Adam loop ignore it, as they do --lam; config.json records it as "
        "used, or null)",
    )
    weight_decay: float | None = _f(
        None, "Adam's decoupled weight decay (default: 1.0 for --score mlp, none for linear)"
    )
    batch_size: int | None = _f(
        None,
        "minibatch size for gradient learners: each step draws this many expert pairs and D_R "
        "transitions (default: full batch)",
    )
    patience: int | None = _f(None, "early stopping after this many steps without progress")
    seed: int = _f(0, "seed of the data sets and of training")
    device: str = _f("cpu", "torch device (cpu, cuda, cuda:1, ...)")
    threads: int = _f(
        1,
        "torch's CPU threads for the run (0: torch's default, one a core). One is the fastest "
        "measured for these problem sizes, and several slow down badly on a busy machine "
        "(default 1)",
    )
    out: str | None = _f(None, "run directory (default runs/{env}__{algo}__{seed}__{time})")
    force: bool = _f(False, "replace --out if it exists (once the new run is complete)")
    logdir: str | None = _f(None, "TensorBoard directory (default: the run directory)")
    demos: str | None = _f(
        None,
        "expert demonstrations D_E: a Transitions .npz file, or a local Minari dataset id/path",
    )
    demo_episodes: int | None = _f(
        None, "keep the first N trajectories of --demos (by trajectory id; default: all)"
    )
    demo_every: int = _f(
        1,
        "keep every M-th step of each --demos trajectory, from its first (in step order, after "
        "--demo-episodes; IQ-Learn's offline protocol keeps every 20th)",
    )
    nonexpert_demos: str | None = _f(
        None,
        "non-expert transitions D_NE (.npz or Minari) instead of sampling --nonexpert-trajectories "
        "random-policy episodes",
    )
    transfer_seed: int | None = _f(
        None,
        "also score the output on the Garnet of this seed's dynamics with the source reward "
        "(reward transfer; an IRL reward is re-optimised there, an IL policy used as it is)",
    )
    transfer_gamma: float | None = _f(
        None, "also score the output on the source dynamics with this discount (reward transfer)"
    )
    transfer_env_kwargs: str = _f(
        "",
        "also score the run on --env with changed dynamics, a JSON object of constructor "
        "arguments or numeric attributes, e.g. '{\"length\": 1.0}' (CartPole's pole twice as "
        "long): the policy's return there, and a learned reward re-optimised there",
    )
    reoptimise: bool | None = _f(
        None,
        "re-optimise a learned reward with stable-baselines3's DQN on the env and report the "
        "agent's true return (default: on for CSI on an env without a model; the rl extra)",
    )
    rl_steps: int | None = _f(
        None, "DQN's environment steps for --reoptimise (default: rl-zoo3's for the task)"
    )
    eval_episodes: int = _f(20, "rollouts to score a policy when the env has no model")
    eval_seed: int | None = _f(
        None, "reset seed of the first evaluation episode (default: 1,000,000 + --seed)"
    )
    expert_return: float | None = _f(
        None,
        "the expert's mean return, for the normalised score (default: the reference table of "
        "lfd_torch.envs.reference for its tasks)",
    )
    no_progress: bool = _f(False, "hide the progress bar")
    memory_budget: float = _f(
        8.0,
        "GiB a Garnet run may take by its size estimate (--n-dims, basis, learner); a larger "
        "estimate is refused before any work",
    )


class UsageError(Exception):
    """A bad flag or file: reported in one line, exit code 2."""


class _DefaultsOnce(argparse.ArgumentDefaultsHelpFormatter):
    """Adds ``(default: X)`` to a flag's help unless the help already states its default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "default" in text or default is None or default is False or default == "":
            return text
        return super()._get_help_string(action) or text


class _Parser(argparse.ArgumentParser):
    """One-line errors with a "did you mean" for misspelt flags and choices (exit code 2)."""

    def error(self, message: str) -> NoReturn:
        import difflib
        import re

        flags = [s for a in self._actions for s in a.option_strings if s.startswith("--")]
        unknown = re.match(r"unrecognized arguments: (.*)", message)
        if unknown:
            hints = []
            for word in unknown.group(1).split():
                if word.startswith("-"):
                    close = difflib.get_close_matches(word.split("=")[0], flags, n=1, cutoff=0.6)
                    hints.append(f"{word} (did you mean {close[0]}?)" if close else word)
            message = "unknown flag " + ", ".join(hints or [unknown.group(1)])
        choice = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if choice:
            options = re.findall(r"'?([\w.-]+)'?", choice.group(2))
            close = difflib.get_close_matches(choice.group(1), options, n=1, cutoff=0.5)
            if close:
                message += f"; did you mean {close[0]}?"
        self.exit(2, f"error: {message} (python -m lfd_torch.train --help lists the flags)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python -m lfd_torch.train",
        description="Train an imitation learner on a Garnet (or your own demonstrations).",
        formatter_class=_DefaultsOnce,
        allow_abbrev=False,  # --gam must not silently mean --gamma
    )
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        kwargs: dict[str, Any] = {"help": f.metadata["help"], "default": f.default}
        if f.type in ("bool", "bool | None") and f.name not in ("no_progress", "force"):
            kwargs["action"] = argparse.BooleanOptionalAction
        elif f.name in ("no_progress", "force"):
            kwargs["action"] = "store_true"
        elif f.name == "constraint":
            kwargs.update(action="append", default=None, metavar="NAME[:WEIGHT]")
        else:
            kwargs["type"] = {"int": int, "float": float, "str": str}.get(
                str(f.type).split(" | ")[0], str
            )
            if "choices" in f.metadata:
                kwargs["choices"] = f.metadata["choices"]
        parser.add_argument(flag, dest=f.name, **kwargs)
    return parser


def parse_config(argv: Sequence[str] | None = None) -> TrainConfig:
    values = vars(build_parser().parse_args(argv))
    values["constraint"] = values["constraint"] or []
    return TrainConfig(**values)
