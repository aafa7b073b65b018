"""scripts/probe_episodes.py on two tiny episodes: one record per episode and method, every
method of an episode on the same transitions, a classifier's returns recomputed by hand (on the
tiny episodes and on a committed cell), the table's counts, and bad input refused in one line
with nothing written."""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import cartpole_demos
from script_loader import load_script

from lfd_torch.data import Transitions

probe = load_script("probe_episodes")
ROOT = Path(__file__).resolve().parents[1]
EVERY, EVAL = 5, 2
METHODS = ("rcal", "classif", "logreg", "1nn")


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return cartpole_demos(tmp_path_factory.mktemp("demos") / "cartpole.npz")


@pytest.fixture(scope="module")
def records(demos: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    out = tmp_path_factory.mktemp("probe") / "out"
    code = probe.main([
        "--task", "CartPole-v1", "--demos", str(demos), "--episodes", "2", "--every", str(EVERY),
        "--methods", *METHODS, "--eval-episodes", str(EVAL), "--threshold", "30",
        "--lfd-flags", "--steps 5 --nonexpert-trajectories 10", "--out", str(out),
    ])  # fmt: skip
    assert code == 0
    with gzip.open(out / "episodes.jsonl.gz", "rt") as f:
        return out, [json.loads(line) for line in f]


def logreg_returns(x: np.ndarray, y: np.ndarray, episodes: int) -> list[float]:
    """Logistic regression on standardised states, fitted and rolled out here, apart from the
    script, on lfd's held-out CartPole reset seeds of training seed 0."""
    import gymnasium as gym
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    model = make_pipeline(StandardScaler(), LogisticRegression(C=10.0, max_iter=10_000)).fit(x, y)
    env = gym.make("CartPole-v1")
    out = []
    for j in range(episodes):
        obs, _ = env.reset(seed=1_000_000 + j)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(int(model.predict(obs[None].astype(np.float32))[0]))
            total, done = total + float(r), term or trunc
        out.append(total)
    return out


def test_one_record_per_episode_and_method_on_the_episode_subsampled(
    demos: Path, records: tuple[Path, list[dict]]
) -> None:
    _, rows = records
    assert [(r["episode"], r["method"]) for r in rows] == [(e, m) for e in (0, 1) for m in METHODS]
    assert {r["eval_seed"] for r in rows} == {1_000_000}  # lfd's held-out seeds of seed 0
    assert all(r["seen_sha256"] == r["data_sha256"] for r in rows)  # what each learner saw
    data = Transitions.load(demos)
    for e in (0, 1):
        mine = data.select(data.trajectory_ids == e).subsample(EVERY)
        assert {r["data_sha256"] for r in rows if r["episode"] == e} == {
            probe.transitions_hash(mine)
        }
        assert {r["n_transitions"] for r in rows if r["episode"] == e} == {len(mine)}
        assert len(mine) == 12  # 60 steps, every 5th from the first


def test_a_classifier_scores_what_a_hand_rollout_of_it_returns(
    demos: Path, records: tuple[Path, list[dict]]
) -> None:
    _, rows = records
    data = Transitions.load(demos)
    mine = data.select(data.trajectory_ids == 1).subsample(EVERY)
    x, y = mine.states.numpy(), mine.actions.numpy()
    (row,) = [r for r in rows if r["episode"] == 1 and r["method"] == "logreg"]
    assert row["returns"] == logreg_returns(x, y, EVAL)
    nn = [r for r in rows if r["method"] == "1nn"]
    assert all(r["train_accuracy"] == 1.0 for r in nn)  # distinct states: 1-NN fits them all


def test_the_table_counts_the_episodes_at_the_threshold(
    records: tuple[Path, list[dict]],
) -> None:
    out, rows = records
    table = (out / "episodes.md").read_text()
    last = table.strip().splitlines()[-1]
    counts = [sum(r["return_mean"] >= 30 for r in rows if r["method"] == m) for m in METHODS]
    assert last == "| at or above 30 | " + " | ".join(map(str, counts)) + " |"
    assert "--episodes 2" in table  # the command that made it


@pytest.mark.parametrize(
    "extra, says",
    [
        (["--episodes", "3"], "holds 2 episodes"),
        (["--methods", "rcal", "--lfd-flags", "--algo tree"], "leave --env, --demos"),
        (["--every", "0"], "at least 1"),
        (["--every", "30"], "keeps 2 transitions at --every 30"),
        (["--lfd-flags", "--seed 3"], "leave --env, --demos"),
        (["--lfd-flags", "--eval-episodes 3"], "leave --env, --demos"),
        (["--lfd-flags", "--lam '0.1"], "No closing quotation"),
        (["--task", "Acrobot-v1"], "observations have 4 values, the env's have 6"),
        (["--task", "FrozenLake-v1"], "needs vector observations"),
        (["--task", "NoSuch-v0"], "--task NoSuch-v0: cannot make it"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(
    demos: Path, tmp_path: Path, capsys: Any, extra: list[str], says: str
) -> None:
    out = tmp_path / "out"
    argv = ["--task", "CartPole-v1", "--demos", str(demos), "--episodes", "2", "--out", str(out)]
    argv += extra
    assert probe.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err
    assert str(demos.parent) not in err.replace(str(demos), "")  # no temporary file named
    assert not out.exists()


@pytest.mark.parametrize("name", ["none.npz", "no-such-dataset/expert-v0"])
def test_a_missing_file_or_dataset_is_one_line(tmp_path: Path, capsys: Any, name: str) -> None:
    if name.endswith(".npz"):
        name = str(tmp_path / name)
    else:
        pytest.importorskip("minari")
    argv = ["--task", "CartPole-v1", "--demos", name, "--out", str(tmp_path / "out")]
    assert probe.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and name in err
    assert not (tmp_path / "out").exists()


def test_a_committed_cell_is_what_a_hand_rollout_of_its_classifier_returns() -> None:
    """logreg on the second shipped CartPole episode, one step in 20 (25 transitions)."""
    d = np.load(ROOT / "docs" / "experts" / "CartPole-v1.npz", allow_pickle=False)
    keep = (d["trajectory_ids"] == 1) & (d["steps"] % 20 == 0)
    x, y = d["states"][keep], d["actions"][keep]
    path = ROOT / "docs/benchmarks/episodes/cartpole-1in20/episodes.jsonl.gz"
    with gzip.open(path, "rt") as f:
        (row,) = [r for r in map(json.loads, f) if r["episode"] == 1 and r["method"] == "logreg"]
    assert row["n_transitions"] == len(y) == 25
    assert row["returns"] == logreg_returns(x, y, 20)


@pytest.mark.parametrize("folder", ["cartpole-1in20", "cartpole-ppo-1in20"])
def test_a_committed_probe_is_what_its_records_say_on_the_shipped_episodes(folder: str) -> None:
    out = ROOT / "docs" / "benchmarks" / "episodes" / folder
    with gzip.open(out / "episodes.jsonl.gz", "rt") as f:
        rows = [json.loads(line) for line in f]
    assert (out / "episodes.md").read_text() == probe.markdown(rows)
    args = probe.build_parser().parse_args(rows[0]["command"].split()[2:])
    data = Transitions.load(ROOT / args.demos)
    for e in range(args.episodes):
        mine = data.select(data.trajectory_ids == e).subsample(args.every)
        of_e = [r for r in rows if r["episode"] == e]
        assert [r["method"] for r in of_e] == list(args.methods)
        assert {r["data_sha256"] for r in of_e} == {probe.transitions_hash(mine)}
        assert all(r["seen_sha256"] == r["data_sha256"] for r in of_e)
        for r in of_e:
            assert len(r["returns"]) == args.eval_episodes
            assert r["return_mean"] == pytest.approx(float(np.mean(r["returns"])))
