"""The paper/full side-by-side table (issue 16): each operation's own runs, by set and strategy."""

from __future__ import annotations

from hevmpc.reports.report import operations_table


def run(drive_set: str, strategy: str, gap: float, starts_per_km: float, median_us: float, **extra):
    return {
        "set": drive_set,
        "strategy": strategy,
        "vs_dp_eq_pct": gap,
        "fuel_kg": 0.3,
        "engine_starts_per_km": starts_per_km,
        "compute_us": {"median": median_us},
        **extra,
    }


def test_side_by_side_means_and_missing_cells():
    paper = [run("trained", "nmpc", 0.1, 0.8, 600.0), run("trained", "nmpc", 0.3, 1.0, 700.0)]
    full = [
        run("trained", "nmpc", 1.0, 2.0, 1000.0),
        run("trained", "nmpc", 2.0, 2.0, 1200.0, variant="N=1"),  # an ablation: not the study's own
        run("untrained", "dnn", 3.0, 4.0, 10.0),
    ]
    table = operations_table({"paper": paper, "full": full})
    rows = {(r[0], r[1]): r[2:] for r in table.rows}
    assert rows[("trained", "nmpc")] == [
        "+0.20",
        "0.3000",
        "0.90",
        "650.0",
        "+1.00",
        "0.3000",
        "2.00",
        "1000.0",
    ]
    assert rows[("untrained", "dnn")][:4] == ["-"] * 4 and rows[("untrained", "dnn")][4] == "+3.00"
    assert ("untrained", "nmpc") not in rows
    assert table.header[2] == "paper: vs DP eq. %" and table.header[6] == "full: vs DP eq. %"
