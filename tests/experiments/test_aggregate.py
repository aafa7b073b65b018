"""Aggregation of results.jsonl: hand-computed statistics, files, figures, claim verdicts."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lfd_torch.evaluation import per_garnet_stats
from lfd_torch.experiments import aggregate as A
from lfd_torch.experiments import claims as C

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def record(algo: str, h_e: int, garnet: int, dataset: int, t: Any, **extra: Any) -> dict:
    base = {
        "figure": 7,
        "setting": 1,
        "d": 2,
        "algo": algo,
        "H_E": h_e,
        "garnet": garnet,
        "dataset": dataset,
        "T": t,
        "T_policy": None,
        "T_mixture": None,
        "seconds": 1.0,
        "seed": 0,
        "config_hash": "x",
    }
    return {**base, **extra}


def grid(algo: str, t: list[list[float]], h_e: int = 5, **extra: Any) -> list[dict]:
    """Records for T[p][q] (Garnet p, data set q; rows may differ in length)."""
    return [
        record(algo, h_e, p, q, v, **extra) for p, row in enumerate(t) for q, v in enumerate(row)
    ]


def only(rows: list[dict], **match: Any) -> dict:
    hits = [r for r in rows if all(r[k] == v for k, v in match.items())]
    assert len(hits) == 1, hits
    return hits[0]


# ----------------------------------------------------------------------------------- statistics


def test_hand_computed_mean_and_std() -> None:
    # Garnet 0: mean 0.2, std sqrt(0.02 / 3); Garnet 1: mean 0.6, std sqrt(0.08 / 3) (the
    # paper's 1/10 for 10 data sets: 1/3 here) -> mean_T 0.4, std_A (0.0816 + 0.1633) / 2
    t = [[0.1, 0.2, 0.3], [0.4, 0.6, 0.8]]
    recs = grid("CSI", t, seconds=2.0, T_policy=0.5) + grid("Classif", t, seconds=4.0)
    rows = A.summarize(recs)
    csi = only(rows, algo="CSI")
    assert (csi["n_garnets"], csi["n_datasets"], csi["n_runs"]) == (2, 3, 6)
    assert csi["mean_T"] == pytest.approx(0.4)
    assert csi["std_A"] == pytest.approx((np.sqrt(0.02 / 3) + np.sqrt(0.08 / 3)) / 2)
    assert (csi["mean_T"], csi["std_A"]) == pytest.approx(per_garnet_stats(np.array(t)))
    assert csi["mean_seconds"] == pytest.approx(2.0)
    assert csi["mean_T_policy"] == pytest.approx(0.5)
    assert csi["mean_T_mixture"] is None
    assert only(rows, algo="Classif")["mean_T_policy"] is None
    assert (csi["figure"], csi["setting"], csi["d"], csi["H_E"]) == (7, 1, 2, 5)
    # the paper's order of algorithms, not alphabetical
    assert [r["algo"] for r in rows] == ["Classif", "CSI"]
    # two Garnets: the bootstrap means are 0.2, 0.4 or 0.6
    assert 0.2 - 1e-12 <= csi["ci_low"] <= csi["mean_T"] <= csi["ci_high"] <= 0.6 + 1e-12


def test_matches_per_garnet_stats_on_rectangular_data() -> None:
    t = np.random.default_rng(3).uniform(size=(7, 4))
    row = A.summarize(grid("SCIRL", t.tolist()))[0]
    assert (row["mean_T"], row["std_A"]) == pytest.approx(per_garnet_stats(t))


def test_single_dataset_per_garnet_has_zero_std() -> None:
    row = A.summarize(grid("Tree", [[0.1], [0.3]]))[0]
    assert row["std_A"] == 0.0 and row["mean_T"] == pytest.approx(0.2)


def test_ragged_garnets() -> None:
    # Garnet 0: 3 data sets, std sqrt(0.02 / 3); Garnet 1: one data set, std 0
    row = A.summarize(grid("MMP", [[0.1, 0.2, 0.3], [0.5]]))[0]
    assert (row["n_garnets"], row["n_datasets"], row["n_runs"]) == (2, 3, 4)
    assert row["mean_T"] == pytest.approx(1.1 / 4)  # pooled over all (p, q)
    assert row["std_A"] == pytest.approx(np.sqrt(0.02 / 3) / 2)
    assert row["ci_low"] <= row["mean_T"] <= row["ci_high"]


def test_bootstrap_deterministic_and_seeded() -> None:
    t = np.random.default_rng(0).uniform(size=(20, 3)).tolist()
    a = A.summarize(grid("Proj", t), seed=0)[0]
    b = A.summarize(grid("Proj", t), seed=0)[0]
    c = A.summarize(grid("Proj", t), seed=1)[0]
    assert (a["ci_low"], a["ci_high"]) == (b["ci_low"], b["ci_high"])
    assert (a["ci_low"], a["ci_high"]) != (c["ci_low"], c["ci_high"])
    assert a["ci_low"] < a["mean_T"] < a["ci_high"]
    # a row's interval does not depend on the other rows present
    d = only(A.summarize(grid("Proj", t) + grid("MWAL", t)), algo="Proj")
    assert (a["ci_low"], a["ci_high"]) == (d["ci_low"], d["ci_high"])


def test_bootstrap_collapses_when_garnets_agree() -> None:
    row = A.summarize(grid("MWAL", [[0.25, 0.75], [0.75, 0.25], [0.5, 0.5]]))[0]
    assert row["ci_low"] == pytest.approx(0.5) and row["ci_high"] == pytest.approx(0.5)
    assert row["std_A"] > 0


def test_duplicates_last_wins_and_nonfinite_counted() -> None:
    recs = grid("RCAL", [[0.1, 0.3]]) + [record("RCAL", 5, 0, 1, 0.5)]
    recs += [record("RCAL", 5, 1, 0, None), record("RCAL", 5, 1, 1, float("nan"))]
    row = A.summarize(recs)[0]
    assert row["mean_T"] == pytest.approx(0.3)  # (0.1 + 0.5) / 2
    assert (row["n_garnets"], row["n_runs"], row["n_nonfinite"]) == (1, 2, 2)
    empty = A.summarize([record("RCAL", 5, 0, 0, None)])[0]
    assert empty["mean_T"] is None and empty["n_nonfinite"] == 1


# ---------------------------------------------------------------------------------------- files


def write_lines(path: Path, lines: list[str], newline_at_end: bool = True) -> Path:
    path.write_text("\n".join(lines) + ("\n" if newline_at_end else ""))
    return path


def test_load_records_ignores_truncated_last_line(tmp_path: Path) -> None:
    good = [json.dumps(r) for r in grid("CSI", [[0.1, 0.2]])]
    path = write_lines(tmp_path / "r.jsonl", [*good, good[0][:20]], newline_at_end=False)
    with pytest.warns(UserWarning, match="truncated"):
        recs = A.load_records(path)
    assert len(recs) == 2 and recs[1]["dataset"] == 1
    assert A.load_records(write_lines(tmp_path / "e.jsonl", [])) == []


def test_load_records_reads_gzip(tmp_path: Path) -> None:
    import gzip

    recs = grid("CSI", [[0.1, 0.2], [0.3, 0.4]])
    plain = write_lines(tmp_path / "r.jsonl", [json.dumps(r) for r in recs])
    packed = tmp_path / "r.jsonl.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    assert A.load_records(packed) == A.load_records(plain) == recs


def test_load_records_corrupt_middle_line_names_it(tmp_path: Path) -> None:
    good = [json.dumps(r) for r in grid("CSI", [[0.1, 0.2]])]
    path = write_lines(tmp_path / "r.jsonl", [good[0], "", '{"figure": 7,', good[1]])
    with pytest.raises(ValueError, match=r"r\.jsonl:3: corrupt"):
        A.load_records(path)
    path = write_lines(tmp_path / "k.jsonl", [good[0], json.dumps({"figure": 7})])
    with pytest.raises(ValueError, match=r":2: record lacks algo"):
        A.load_records(path)


def test_summary_csv_columns(tmp_path: Path) -> None:
    rows = A.summarize(grid("CSI", [[0.1, 0.2]]) + grid("Proj", [[0.3]], T_mixture=0.4))
    path = A.write_summary_csv(rows, tmp_path / "out" / "summary.csv")
    with path.open() as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == A.SUMMARY_COLUMNS
        back = list(reader)
    assert [r["algo"] for r in back] == ["CSI", "Proj"]
    assert float(back[0]["mean_T"]) == pytest.approx(0.15)
    assert back[0]["mean_T_mixture"] == "" and float(back[1]["mean_T_mixture"]) == 0.4
    assert not list(path.parent.glob(".*.tmp"))  # no temporary file left behind


def test_plot_figure_writes_png(tmp_path: Path) -> None:
    recs = []
    for h in (5, 10, 20, 50, 100, 200):
        recs += grid("CSI", [[0.1 / h, 0.2 / h], [0.3 / h, 0.1 / h]], h_e=h)
        recs += grid("MMP", [[0.5, 0.2], [0.4, 0.3]], h_e=h)
    path = A.plot_figure(A.summarize(recs), 7, tmp_path / "fig7.png")
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and len(data) > 1000
    with pytest.raises(ValueError, match="figure 9"):
        A.plot_figure(A.summarize(recs), 9, tmp_path / "fig9.png")


def test_line_styles_never_share_a_colour_with_the_extra_lines() -> None:
    from lfd_torch.experiments.figures import ALGORITHMS

    algos = [*ALGORITHMS, "CSI+state-only", "CSI-linear+state-only", "RCAL+state-only:3"]
    styles = [A.line_style(a, algos) for a in algos]
    assert len({s["color"] for s in styles}) == len(algos)
    assert len({(s["color"], s["marker"]) for s in styles}) == len(algos)
    assert [s["linestyle"] for s in styles] == ["-"] * len(ALGORITHMS) + ["--"] * 3
    # an algorithm keeps its style whatever else the plot holds
    assert A.line_style("SCIRL", ["SCIRL"]) == A.line_style("SCIRL", algos)


def test_write_all(tmp_path: Path) -> None:
    recs = grid("CSI", [[0.1, 0.2]]) + [
        {**r, "figure": 9, "setting": 3} for r in grid("SCIRL", [[0.3]])
    ]
    src = write_lines(tmp_path / "results.jsonl", [json.dumps(r) for r in recs])
    paths = A.write_all(src, tmp_path / "agg")
    assert set(paths) == {"summary", "claims", "fig7", "fig9", "tensorboard"}
    assert all(p.exists() for p in paths.values())
    assert paths["fig9"].read_bytes()[:8] == PNG_SIGNATURE
    md = paths["claims"].read_text()
    assert "| claim | numbers | verdict |" in md and "never edit" in md


# --------------------------------------------------------------------------------------- claims

H_GRID = (5, 50, 200)
LOW_STD = ("Classif", "RCAL", "SCIRL", "Tree", "CSI")


def rows_of(figure: int, t: dict[str, Any], seconds: dict[str, float] | None = None) -> list[dict]:
    """Summary rows for one figure: ``t[algo]`` is a T per H_E (a list) or a constant."""
    out = []
    for algo, v in t.items():
        for i, h in enumerate(H_GRID):
            out.append(
                {
                    "figure": figure,
                    "algo": algo,
                    "H_E": h,
                    "mean_T": v[i] if isinstance(v, list) else v,
                    "std_A": 0.01 if algo in LOW_STD else 0.1,
                    "mean_seconds": (seconds or {}).get(algo, 1.0),
                }
            )
    return out


SETTING_1 = {
    "SCIRL": 0.05,
    "CSI": 0.08,
    "RCAL": 0.085,
    "Classif": 0.3,
    "Tree": 0.35,
    # worse than CSI/SCIRL at small H_E, within 20% of SCIRL at the largest, below the IL ones
    "Proj": [0.28, 0.2, 0.12],
    "MWAL": [0.25, 0.12, 0.055],
    "MMP": [0.25, 0.12, 0.058],
}
SETTING_2 = {
    **SETTING_1,
    "SCIRL": 0.06,
    "CSI": 0.2,
    "RCAL": 0.1,
    "Proj": [0.6, 0.5, 0.4],
    "MWAL": [0.5, 0.3, 0.2],
    "MMP": [0.5, 0.3, 0.2],
}
SETTING_3 = {"CSI": 0.1, "RCAL": 0.11, "SCIRL": 0.3, "Proj": 0.3, "MWAL": 0.3, "MMP": 0.3}
SETTING_4 = {**{a: 0.15 for a in A.IRL_ALL}, "Classif": 0.1, "RCAL": 0.1, "Tree": 0.3}
FAST = {"SCIRL": 1.0, "CSI": 2.0, "Proj": 10.0, "MWAL": 20.0, "MMP": 30.0}


def paper_like(seconds: dict[str, float] = FAST) -> list[dict]:
    return (
        rows_of(6, SETTING_1, seconds)
        + rows_of(7, SETTING_1, seconds)
        + rows_of(8, SETTING_2, seconds)
        + rows_of(9, SETTING_3, seconds)
        + rows_of(10, SETTING_4, seconds)
    )


def verdicts(rows: list[dict]) -> dict[int, str]:
    return {c["id"]: c["verdict"] for c in A.check_claims(rows)}


def test_claims_supported_on_engineered_data() -> None:
    claims = A.check_claims(paper_like())
    assert [c["verdict"] for c in claims] == ["supported"] * 5, [c["numbers"] for c in claims]
    assert [len(c["parts"]) for c in claims] == [10, 5, 2, 2, 5]
    assert "SCIRL 1 s" in claims[4]["numbers"] and "MMP 30 s" in claims[4]["numbers"]


def test_claim5_contradicted_and_partly() -> None:
    slow = {**FAST, "SCIRL": 100.0}
    assert verdicts(paper_like(slow))[5] == "contradicted (0/5 parts)"
    rows = [r for r in paper_like() if r["figure"] != 8]
    rows += rows_of(8, SETTING_2, slow)
    assert verdicts(rows)[5] == "partly supported (4/5 parts)"
    # claim 5 is over the figures present: fewer figures, still "supported"
    assert verdicts(rows_of(7, SETTING_1, FAST))[5] == "supported"


def test_claims_partly_and_contradicted_parts() -> None:
    rows = [r for r in paper_like() if r["figure"] != 9]
    rows += rows_of(9, {**SETTING_3, "SCIRL": 0.05})  # SCIRL beats CSI in fig 9
    assert verdicts(rows)[3] == "partly supported (1/2 parts)"
    rows = [r for r in paper_like() if r["figure"] != 10]
    rows += rows_of(10, {**SETTING_4, "SCIRL": 0.05, "Tree": 0.1})
    assert verdicts(rows)[4] == "contradicted (0/2 parts)"


def part(rows: list[dict], pid: str) -> bool | None:
    claims = A.check_claims(rows)
    return {p["id"]: p["holds"] for c in claims for p in c["parts"]}[pid]


def test_claim_rules_follow_the_papers_wording() -> None:
    base = paper_like()

    def fig(f: int, **change: Any) -> list[dict]:
        table = {6: SETTING_1, 7: SETTING_1, 8: SETTING_2, 9: SETTING_3, 10: SETTING_4}[f]
        return [r for r in base if r["figure"] != f] + rows_of(f, {**table, **change}, FAST)

    # 1.7 "MMP and MWAL obtain the same performance at large H_E": a leader all along holds,
    # one that stays 30% above the better of CSI/SCIRL at H_E = 200 does not
    assert part(fig(7, MMP=[0.01, 0.01, 0.01]), "1.7") is True
    assert part(fig(7, MWAL=[0.25, 0.12, 0.065]), "1.7") is False  # 0.065 > 1.2 * 0.05
    # 1.8 "IRL algorithms outperform IL algorithms except RCAL": all five, Proj included
    assert part(fig(7, Proj=[0.5, 0.4, 0.3]), "1.8") is False  # Proj 0.4 > Classif 0.3
    # 2.1 SCIRL against the other IRL algorithms of fig 8, not against itself in fig 7
    assert part(fig(8, SCIRL=0.15, MMP=[0.2, 0.1, 0.05]), "2.1") is False  # MMP avg 0.117
    assert part(fig(8, SCIRL=0.15), "2.1") is True
    # 2.4 CSI's loss comes from its regression step: RCAL, its first step, below CSI
    assert part(fig(8, RCAL=0.25), "2.4") is False
    assert part(base, "2.4") is True


def test_paired_interval_by_hand() -> None:
    # two Garnets, differences 1 and 3: the bootstrap means are 1, 2 or 3 (probability 1/4,
    # 1/2, 1/4), so the 95% percentile interval is [1, 3] around the mean difference 2
    pair = C._paired({0: 1.0, 1: 3.0, 7: 9.0}, {0: 0.0, 1: 0.0})
    assert pair == {"diff": 2.0, "low": 1.0, "high": 3.0, "n": 2}
    assert C._paired({0: 1.0}, {0: 0.0}) is None  # one shared Garnet: no interval
    assert C._paired(None, {0: 0.0}) is None


def with_garnets(rows: list[dict], figure: int, noise: dict[str, list[float]]) -> list[dict]:
    """Per-Garnet T for ``figure``'s rows: the row's mean plus ``noise[algo]`` (mean zero)."""
    out = []
    for r in rows:
        r = dict(r)
        if r["figure"] == figure:
            e = noise.get(r["algo"], [0.0] * 4)
            r["per_garnet"] = {"mean_T": {p: r["mean_T"] + v for p, v in enumerate(e)}}
        out.append(r)
    return out


def test_claim_margins_from_paired_garnets() -> None:
    base = [r for r in paper_like() if r["figure"] != 9]
    noise = {"SCIRL": [0.1, -0.1, 0.1, -0.1]}
    # CSI 0.1 against SCIRL 0.12: below on average, but the Garnets disagree -> within noise
    close = with_garnets(base + rows_of(9, {**SETTING_3, "SCIRL": 0.12}), 9, noise)
    p31 = next(p for c in A.check_claims(close) for p in c["parts"] if p["id"] == "3.1")
    assert p31["holds"] is True and p31["margin"] == "within noise"
    assert "CSI - SCIRL: -0.02, paired 95% CI [-0.12, 0.08] over 4 Garnets" in p31["numbers"]
    assert verdicts(close)[3] == "supported; within noise: 3.1"
    # SCIRL 0.3: every Garnet agrees -> clear, and the verdict carries no note
    far = with_garnets(base + rows_of(9, SETTING_3), 9, noise)
    p31 = next(p for c in A.check_claims(far) for p in c["parts"] if p["id"] == "3.1")
    assert p31["margin"] == "clear" and verdicts(far)[3] == "supported"


def test_margin_of_a_group_is_its_least_clear_pair() -> None:
    # fig 9: CSI 0.1 below SCIRL 0.3 on every Garnet; MMP 0.32 is further away on average but
    # its Garnets spread across CSI's value: the part holds, and MMP's pair makes it noisy
    base = [r for r in paper_like() if r["figure"] != 9]
    rows = with_garnets(
        base + rows_of(9, {**SETTING_3, "MMP": 0.32}), 9, {"MMP": [0.5, -0.5, 0.5, -0.5]}
    )
    p31 = next(p for c in A.check_claims(rows) for p in c["parts"] if p["id"] == "3.1")
    assert p31["holds"] is True and p31["margin"] == "within noise"
    assert "CSI - MMP: -0.22" in p31["numbers"]


def test_figures_of_a_partial_sweep_are_compared_on_the_garnets_both_hold() -> None:
    # 2.3 "CSI worse in fig 8": fig 7 on 4 Garnets (mean 0.25), fig 8 on 2 (mean 0.41): the
    # figures' own means would say it holds, but on the 2 Garnets both hold fig 8 is lower
    # (0.41 against 0.5): it does not, by a clear margin
    def pg(rows: list[dict], f: int, algo: str, values: dict[int, float]) -> None:
        for r in rows:
            if r["figure"] == f and r["algo"] == algo:
                r["mean_T"] = float(np.mean(list(values.values())))
                r["per_garnet"] = {"mean_T": dict(values)}

    rows = [dict(r) for r in paper_like()]
    pg(rows, 7, "CSI", {0: 0.5, 1: 0.5, 2: 0.0, 3: 0.0})
    pg(rows, 8, "CSI", {0: 0.4, 1: 0.42})
    p23 = next(p for c in A.check_claims(rows) for p in c["parts"] if p["id"] == "2.3")
    assert p23["holds"] is False and p23["margin"] == "clear"
    assert "on the 2 Garnets both hold: fig 7 0.5, fig 8 0.41" in p23["numbers"]
    assert "fig 8 - fig 7: -0.09, paired 95% CI [-0.1, -0.08] over 2 Garnets" in p23["numbers"]


def test_summary_rows_carry_per_garnet_values() -> None:
    t = [[0.1, 0.2, 0.3], [0.4, 0.6, 0.8]]
    row = A.summarize(grid("CSI", t, seconds=2.0))[0]
    assert row["per_garnet"]["mean_T"] == pytest.approx({0: 0.2, 1: 0.6})
    assert row["per_garnet"]["std_A"] == pytest.approx({0: np.sqrt(0.02 / 3), 1: np.sqrt(0.08 / 3)})
    assert row["per_garnet"]["mean_seconds"] == {0: 2.0, 1: 2.0}


def test_claims_not_tested_when_figures_missing() -> None:
    v = verdicts([])
    assert all(s.startswith("not tested (missing: ") for s in v.values()), v
    assert "fig 6" in v[1] and "fig 8" in v[2] and "fig 9" in v[3] and "fig 10" in v[4]
    only7 = verdicts(rows_of(7, SETTING_1, FAST))
    assert only7[1] == "partly supported (5/10 parts); 5/10 parts not tested (missing: fig 6)"
    assert only7[2].startswith("not tested (missing: ") and "fig 8" in only7[2]
    # an algorithm missing from a figure leaves the parts that need it untested
    no_mmp = [r for r in paper_like() if not (r["figure"] == 9 and r["algo"] == "MMP")]
    assert verdicts(no_mmp)[3] == (
        "partly supported (1/2 parts); 1/2 parts not tested (missing: fig 9 MMP)"
    )


def test_claims_md_table(tmp_path: Path) -> None:
    path = A.write_claims_md(A.check_claims(paper_like()), tmp_path / "claims.md")
    lines = path.read_text().splitlines()
    head = lines.index("| claim | numbers | verdict |")
    table = lines[head + 2 : head + 7]
    assert len(table) == 5 and all(line.endswith("| supported |") for line in table)
    assert all(line.count(" | ") == 2 for line in table)  # no stray cell separators


def test_claims_never_crash_on_partial_data(tmp_path: Path) -> None:
    rows = paper_like()
    rng = np.random.default_rng(0)
    for keep in (0.05, 0.3, 0.7):
        subset = [r for r in rows if rng.uniform() < keep]
        subset += [{**rows[0], "H_E": 7, "mean_T": None, "std_A": None, "mean_seconds": None}]
        claims = A.check_claims(subset)
        assert len(claims) == 5 and all(c["verdict"] for c in claims)
        A.write_claims_md(claims, tmp_path / "claims.md")


def test_coverage_counts_what_each_figure_rests_on(tmp_path: Path) -> None:
    # fig 7: Garnet 0 with 3 data sets, Garnet 1 with 1, two algorithms; fig 8: one run
    records = grid("MMP", [[0.1, 0.2, 0.3], [0.5]]) + grid("Tree", [[0.4], [0.6]])
    records += [record("MMP", 5, 0, 0, 0.2, figure=8, setting=2)]
    rows = A.summarize(records)
    assert A.coverage(rows) == {7: (2, 3, 6), 8: (1, 1, 1)}
    text = A.write_claims_md(A.check_claims(rows), tmp_path / "c.md", A.coverage(rows))
    assert "fig 7: 2 Garnets x 3 data sets (6 runs); fig 8: 1 Garnets x 1 data sets (1 runs)" in (
        text.read_text()
    )


def test_a_comparison_across_figures_of_a_partial_sweep_uses_the_garnets_both_hold() -> None:
    """Figure 7 on Garnets 0-5, figure 8 on Garnets 0-2 only, with figure 8 equal to figure 7
    on those three: the two figures are the same there, whatever Garnets 3-5 hold."""
    fig7 = [[0.2, 0.2], [0.4, 0.4], [0.6, 0.6], [0.9, 0.9], [0.9, 0.9], [0.9, 0.9]]
    recs = grid("Tree", fig7) + [{**r, "figure": 8, "setting": 2} for r in grid("Tree", fig7[:3])]
    rs = C._Rows(A.summarize(recs))
    part = C._across(rs, "x", "Tree", 7, 8, lambda a, b: abs(a - b) < 1e-12, "equal", paired=False)
    assert part["holds"], part["numbers"]
    assert (
        "on the 3 Garnets both hold" in part["numbers"]
        and "fig 7 0.4, fig 8 0.4" in part["numbers"]
    )
    # with every Garnet in both, the figures' own means (as before)
    full = grid("Tree", fig7) + [{**r, "figure": 8, "setting": 2} for r in grid("Tree", fig7)]
    part = C._across(C._Rows(A.summarize(full)), "x", "Tree", 7, 8, lambda a, b: a == b, "eq")
    assert part["holds"] and "both hold" not in part["numbers"]
