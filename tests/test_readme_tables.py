"""scripts/readme_tables.py: the per-line means it prints and the side-by-side comparison."""

from __future__ import annotations

from script_loader import load_script

tables = load_script("readme_tables")


def _row(figure: int, algo: str, t: float | None) -> dict:
    return {"figure": figure, "algo": algo, "mean_T": t}


def test_means_average_the_rows_of_each_figure_and_line() -> None:
    rows = [
        _row(7, "RCAL", 0.2),
        _row(7, "RCAL", 0.5),
        _row(8, "RCAL", 0.1),
        _row(7, "SCIRL", None),
    ]
    means = tables._means(rows, "mean_T")
    assert means == {(7, "RCAL"): 0.35, (8, "RCAL"): 0.1}  # SCIRL's None is not a value


def test_every_line_gets_a_column_algorithms_first() -> None:
    new = {(7, "CSI+state-only"): 0.2, (7, "RCAL"): 0.3, (7, "Classif"): 0.4}
    old = {(7, "Classif"): 0.5, (7, "AAA-extra"): 0.6}
    header = tables._table(new, 3, old)[0]
    assert header == "| figure | Classif | RCAL | AAA-extra | CSI+state-only |"


def test_compared_cells_read_new_then_old() -> None:
    new = {(7, "Classif"): 0.25, (7, "RCAL"): 0.125}
    old = {(7, "Classif"): 0.5}
    row = tables._table(new, 3, old)[2]
    assert row == "| 7 (setting 1) | 0.250 (0.500) | 0.125 |"
    assert tables._table(new, 2)[2] == "| 7 (setting 1) | 0.25 | 0.12 |"


def test_claims_table_marks_the_parts_whose_result_changed() -> None:
    def claims(*holds: bool | None) -> list[dict]:
        parts = [
            {"id": f"3.{j}", "part": f"test {j}", "holds": h, "margin": None}
            for j, h in enumerate(holds, 1)
        ]
        return [{"id": 3, "claim": "c", "verdict": "v", "parts": parts}]

    out = tables._claims_table(claims(True, False, None), claims(True, True, False))
    assert out[2:] == [
        "| 3.1 | test 1 | holds | holds |",
        "| 3.2 | test 2 | **fails** | holds |",
        "| 3.3 | test 3 | **not tested** | fails |",
    ]
    assert tables._claims_table(claims(True), None)[2] == "| 3. c | v |"


def test_claims_are_paired_by_what_they_test_not_by_their_ids() -> None:
    """Claim 5 numbers its parts by the figures present: 5.1 is figure 7's in a sweep without
    figure 6 and figure 6's in one with it."""

    def claim5(*figures: int, holds: bool) -> list[dict]:
        parts = [
            {"id": f"5.{j}", "part": f"fig {f}: faster", "holds": holds, "margin": None}
            for j, f in enumerate(figures, 1)
        ]
        return [{"id": 5, "claim": "c", "verdict": "v", "parts": parts}]

    out = tables._claims_table(claim5(7, 10, holds=True), claim5(6, 7, 10, holds=False))
    assert out[2:] == [
        "| 5.1 | fig 7: faster | **holds** | fails |",
        "| 5.2 | fig 10: faster | **holds** | fails |",
    ]
    alone = tables._claims_table(claim5(9, holds=True), claim5(7, holds=True))
    assert alone[2:] == ["| 5.1 | fig 9: faster | holds |  |"]  # no such test in the old sweep
