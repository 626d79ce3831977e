"""Shared checks of the sweep tests: a sweep's rows against the same runs made serially."""

from ibev_energy.metrics.drive_quality import sweep_columns
from ibev_energy.offline.scenario import REPORT_BLOCKS

#: Report fields that differ between runs by nature (timing).
SKIP = {"wall_s"}


def serial_reports(scenarios):
    """Each scenario run in this process with the fast engine, as its JSON-safe report."""
    from ibev_energy.offline.runner import run_scenario
    from ibev_msgs_py.jsonio import json_safe
    return [json_safe(run_scenario(sc, engine="fast").report) for sc in scenarios]


def assert_rows_equal_reports(rows, reports):
    """Every row equals its serial report, bit for bit, in every field a row carries."""
    assert len(rows) == len(reports)
    for i, (row, rep) in enumerate(zip(rows, reports)):
        assert row["error"] == "", row["error"]
        for k, v in rep.items():
            if k in SKIP:
                continue
            if k == "drive_quality":  # a row carries the block's figures as dq_ columns
                for col, want in sweep_columns(v).items():
                    assert row[col] == want, f"row {i} {col}: {row[col]!r} != {want!r}"
                continue
            if k in REPORT_BLOCKS:  # the other blocks stay in the run's JSON line
                continue
            # bit for bit: JSON keeps every double exactly (repr), NaN as null both sides
            assert row[k] == v, f"row {i} {k}: {row[k]!r} != {v!r}"
