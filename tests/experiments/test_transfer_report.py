"""The transfer figure's report (``lfd_torch.experiments.transfer``): its summary columns, its
answers on hand-made records, and ``--figure transfer`` end to end."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from lfd_torch.experiments.aggregate import TRANSFER_COLUMNS, summarize, write_report
from lfd_torch.experiments.transfer import check_transfer, is_irl


def _records(
    t_prime: dict[tuple[str, int], list[float]], source: dict[str, float] | None = None
) -> list[dict]:
    """Figure 7 records, one data set per Garnet: ``T_transfer`` the given per-Garnet values,
    ``T_gamma`` twice them, ``T`` half of them or ``source[algo]``."""
    out = []
    for (algo, h), values in t_prime.items():
        for p, v in enumerate(values):
            out.append(
                {
                    "figure": 7,
                    "setting": 1,
                    "d": 2,
                    "algo": algo,
                    "H_E": h,
                    "garnet": p,
                    "dataset": 0,
                    "T": v / 2 if source is None else source[algo],
                    "T_transfer": v,
                    "T_gamma": 2 * v,
                    "seconds": 0.1,
                }
            )
    return out


def test_families() -> None:
    assert [is_irl(a) for a in ("Classif", "Tree", "RCAL", "RCAL-linear", "RCAL+l2:1")] == [
        False
    ] * 5
    assert all(map(is_irl, ("CSI", "CSI-linear+state-only", "SCIRL", "Proj", "MWAL", "MMP")))


def test_answers_hand_computed() -> None:
    """Four Garnets. At H_E = 5 the best IL line (Tree, mean 0.5) and the best IRL line
    (SCIRL, 0.5) tie Garnet by Garnet up to +-0.1: within noise. At 20 and 50 SCIRL is below
    the best IL line on every Garnet: IRL better, so the answer is "from H_E = 20"."""
    rng = np.random.default_rng(0)
    noise = [0.1, -0.1, 0.1, -0.1]
    data = {
        ("Classif", 5): [0.7] * 4,
        ("Tree", 5): [0.5] * 4,
        ("SCIRL", 5): [0.5 + e for e in noise],
        ("MMP", 5): [0.9] * 4,
        ("Classif", 20): [0.6, 0.7, 0.6, 0.7],
        ("Tree", 20): [0.8] * 4,
        ("SCIRL", 20): [0.3, 0.2, 0.3, 0.2],
        ("MMP", 20): list(rng.uniform(0.4, 0.5, 4)),
        ("Classif", 50): [0.6] * 4,
        ("Tree", 50): [0.65] * 4,
        ("SCIRL", 50): [0.2] * 4,
        ("MMP", 50): [0.25] * 4,
    }
    rows = summarize(_records(data))
    entries = {(e["score"], e["pick"]): e for e in check_transfer(rows)}
    assert set(entries) == {
        ("T", "source"),
        ("T_transfer", "source"),
        ("T_transfer", "target"),
        ("T_gamma", "source"),
        ("T_gamma", "target"),
    }
    # T is half T': both ways pick the same lines
    assert entries[("T_transfer", "target")] == {
        **entries[("T_transfer", "source")],
        "pick": "target",
    }
    entries = {score: e for (score, pick), e in entries.items() if pick == "source"}
    e = entries["T_transfer"]
    assert e["answer"] == 20
    by_h = {b["H_E"]: b for b in e["by_h"]}
    assert (by_h[5]["il"], by_h[5]["irl"], by_h[5]["verdict"]) == ("Tree", "SCIRL", "within noise")
    assert by_h[5]["diff"] == pytest.approx(0.0)
    assert (by_h[20]["il"], by_h[20]["irl"]) == ("Classif", "SCIRL")
    assert by_h[20]["diff"] == pytest.approx(0.65 - 0.25)
    assert by_h[20]["verdict"] == "IRL better" and by_h[20]["low"] > 0
    assert (by_h[50]["il"], by_h[50]["irl"]) == ("Classif", "SCIRL")
    assert by_h[50]["diff"] == pytest.approx(0.4)
    assert entries["T_gamma"]["by_h"][2]["diff"] == pytest.approx(0.8)  # twice T_transfer
    assert entries["T"]["answer"] == 20  # half T_transfer: the same lines, the same verdicts
    assert entries["T"]["by_h"][1]["diff"] == pytest.approx(0.2)


def test_the_lines_compared_are_the_best_on_the_source() -> None:
    """Tree transfers better than Classif, but Classif is the better IL line on the source: the
    comparison takes Classif (the line one would pick before the task changes)."""
    data = {
        ("Classif", 5): [0.6, 0.7, 0.6],
        ("Tree", 5): [0.1, 0.15, 0.1],
        ("SCIRL", 5): [0.3, 0.35, 0.3],
    }
    rows = summarize(_records(data, source={"Classif": 0.2, "Tree": 0.4, "SCIRL": 0.3}))
    entries = {e["pick"]: e for e in check_transfer(rows) if e["score"] == "T_transfer"}
    (b,) = entries["source"]["by_h"]
    assert (b["il"], b["irl"]) == ("Classif", "SCIRL")
    assert b["diff"] == pytest.approx(np.mean([0.3, 0.35, 0.3]))
    assert b["verdict"] == "IRL better" and entries["source"]["answer"] == 5
    # chosen on T' itself, Tree is the best IL line, and it transfers better than SCIRL
    (b,) = entries["target"]["by_h"]
    assert (b["il"], b["irl"]) == ("Tree", "SCIRL")
    assert b["diff"] == pytest.approx(np.mean([0.1, 0.15, 0.1]) - np.mean([0.3, 0.35, 0.3]))
    assert b["verdict"] == "IL better" and entries["target"]["answer"] is None


def test_a_win_that_does_not_last_is_no_answer() -> None:
    data = {
        ("Classif", 5): [0.7] * 3,
        ("SCIRL", 5): [0.2, 0.3, 0.25],
        ("Classif", 50): [0.1, 0.15, 0.1],
        ("SCIRL", 50): [0.5, 0.6, 0.55],
    }
    entry = next(
        e
        for e in check_transfer(summarize(_records(data)))
        if (e["score"], e["pick"]) == ("T_transfer", "source")
    )
    assert entry["answer"] is None
    assert [b["verdict"] for b in entry["by_h"]] == ["IRL better", "IL better"]


def test_report_of_a_transfer_sweep_and_of_another(tmp_path: Path) -> None:
    data = {
        (a, h): [0.3 + 0.1 * i, 0.4, 0.5] for i, a in enumerate(("Tree", "MMP")) for h in (5, 20)
    }
    paths = write_report(_records(data), tmp_path / "t")
    assert {"transfer", "transfer_plot"} <= set(paths)
    header = next(csv.reader((tmp_path / "t" / "summary.csv").open()))
    assert tuple(header[-len(TRANSFER_COLUMNS) :]) == TRANSFER_COLUMNS
    row = next(csv.DictReader((tmp_path / "t" / "summary.csv").open()))
    assert float(row["mean_T_transfer"]) == pytest.approx(0.4)
    assert float(row["mean_T_gamma"]) == pytest.approx(0.8)
    text = (tmp_path / "t" / "transfer.md").read_text()
    assert "| fig 7 (setting 1, d=2) | T_transfer" in text and "| MMP | IRL |" in text
    plain = [
        {k: v for k, v in r.items() if k not in ("T_transfer", "T_gamma")} for r in _records(data)
    ]
    paths = write_report(plain, tmp_path / "p")
    assert "transfer" not in paths and not (tmp_path / "p" / "transfer.md").exists()
    header = next(csv.reader((tmp_path / "p" / "summary.csv").open()))
    assert not set(TRANSFER_COLUMNS) & set(header)


@pytest.mark.integration
def test_figure_transfer_end_to_end(tmp_path: Path, monkeypatch) -> None:
    from lfd_torch.experiments.__main__ import main

    monkeypatch.chdir(tmp_path)
    flags = ["--n-garnets", "2", "--n-datasets", "1", "--h-grid", "5", "--steps", "10"]
    flags += ["--boost-steps", "3", "--solver-iterations", "2", "--workers", "1"]
    flags += ["--algorithms", "Classif,SCIRL", "--no-progress"]
    assert main(["--preset", "quick", "--figure", "transfer", *flags]) == 0
    out = tmp_path / "runs" / "bridging-quick-transfer"
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["sweep"]["figures"] == [7, 8] and sweep["sweep"]["transfer"] is True
    recs = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(recs) == 2 * 2 * 2  # figures x Garnets x algorithms
    for r in recs:
        assert 0 <= r["T_transfer"] <= 2 and 0 <= r["T_gamma"] <= 2
    # figures 7 and 8 share their data sets (the quick preset): Classif ignores the model, so
    # its policy, hence every score, is the same in both
    by = {(r["figure"], r["algo"], r["garnet"]): r for r in recs}
    for p in (0, 1):
        a, b = by[(7, "Classif", p)], by[(8, "Classif", p)]
        assert (a["T"], a["T_transfer"], a["T_gamma"]) == (b["T"], b["T_transfer"], b["T_gamma"])
    assert (out / "transfer.md").exists() and (out / "transfer.png").exists()
