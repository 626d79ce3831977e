"""The sweep's journal, outputs, batches and tasks, in this process (no cluster)."""

import json
import math

import pytest

from ibev_energy.offline import sweep
from ibev_energy.offline.runner import REPORT_KEYS, Scenario


def _rec(key, e4=1.0):
    return {"run_key": key, "report": {"E4_Wh": e4, "error": ""}}


def test_a_cut_last_line_is_removed_and_bad_lines_skipped(tmp_path):
    path = tmp_path / "journal.jsonl"
    path.write_bytes(b'{"run_key": "a", "report": {"E4_Wh": 1.0}}\n'
                     b'not json\n'
                     b'{"run_key": "a", "report": {"E4_Wh": 2.0}}\n'
                     b'{"run_key": "b", "rep')
    j = sweep.Journal(path)
    assert set(j.records) == {"a"} and j.records["a"]["report"]["E4_Wh"] == 1.0
    assert j.bad_lines == 1 and j.cut_bytes == len(b'{"run_key": "b", "rep')
    j.append(_rec("b"))
    j.append(_rec("b", 5.0))  # a second delivery of a key is not written
    j.close()
    lines = path.read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[-1]) == _rec("b")
    again = sweep.Journal(path)
    assert set(again.records) == {"a", "b"} and again.cut_bytes == 0
    again.close()


def test_batches_keep_grid_order_and_shrink_towards_the_end():
    items = [(str(i), Scenario(cycle="nedc", seed=i)) for i in range(200)]
    one_s = sweep.estimate_s(items[0][1])  # 1179 s at 100 Hz
    assert one_s == pytest.approx(sweep.EST_BUILD_S + sweep.EST_STEP_S["fast"] * 117_900)
    batches = sweep.plan_batches(items, threads=2, batch_s=1.0)
    assert [k for b in batches for k, _ in b] == [str(i) for i in range(200)]
    sizes = [len(b) for b in batches]
    assert sizes[0] == math.ceil(1.0 / one_s)  # the longest task: batch_s
    assert sizes == sorted(sizes, reverse=True)  # guided: never longer than the one before
    assert sizes[-4:] == [1] * 4  # the last ones spread over both workers run by run
    # each task closes at the first run that reaches min(batch_s, work left / (4 x 2))
    left_s = 200 * one_s
    for n in sizes:
        target = min(1.0, left_s / (sweep.TASKS_PER_WORKER * 2))
        assert (n - 1) * one_s < target + 1e-9 and (target - 1e-9 <= n * one_s or n == 1)
        left_s -= n * one_s
    assert len(sweep.plan_batches(items[:40], threads=2, batch_s=0.0)) == 40
    # a reference-engine NEDC run alone is longer than batch_s: one run per task
    assert [len(b) for b in sweep.plan_batches(items[:6], threads=1, batch_s=1.0,
                                               engine="reference")] == [1] * 6
    assert sweep.plan_batches([], threads=2) == []


def test_a_failing_run_is_recorded_and_the_batch_goes_on(monkeypatch):
    real = sweep.run_scenario

    def flaky(sc, engine):
        if sc.seed == 1:
            raise RuntimeError("boom")
        return real(sc, engine=engine)

    monkeypatch.setattr(sweep, "run_scenario", flaky)
    items = [("k0", Scenario(estimator="none", seed=0)), ("k1", Scenario(estimator="none", seed=1))]
    out = sweep.run_batch(items, "fast", sweep.code_identity())
    (k0, r0, keep0), (k1, r1, keep1) = out["rows"]
    assert (k0, r0["error"], keep0) == ("k0", "", True) and r0["E4_Wh"] > 0
    assert (k1, r1["error"], keep1) == ("k1", "RuntimeError: boom", True)
    assert r1["E4_Wh"] is None and r1["seed"] == 1 and len(r1["params_sha256"]) == 64
    assert set(REPORT_KEYS) <= set(r1)


def test_a_worker_with_other_code_gives_errors_that_are_not_kept():
    code = dict(sweep.code_identity(), commit="0" * 40)
    out = sweep.run_batch([("k", Scenario())], "fast", code)
    (key, rep, keep), = out["rows"]
    assert not keep and rep["error"].startswith("code version mismatch")


def test_outputs_write_whole_parquet_parts_with_one_schema(tmp_path, monkeypatch):
    import pyarrow.dataset as ds
    monkeypatch.setattr(sweep, "PARQUET_PART_ROWS", 2)
    pq_dir = tmp_path / sweep.PARQUET_DIR
    pq_dir.mkdir()
    (pq_dir / "part-00009.parquet").write_text("from the last sweep")
    (pq_dir / ".part-00003.parquet.tmp").write_text("cut short")
    cols = list(sweep.CSV_COLUMNS) + ["vehicle.m_v_kg", "grid_index"]
    outs = sweep.OrderedOutputs(tmp_path, cols)
    ok = {k: None for k in cols}
    ok.update(model="IMK-1", E4_Wh=1.5, seed=0, noise=False, error="", grid_index=0,
              **{"vehicle.m_v_kg": 700.0})
    bad = dict(ok, E4_Wh=None, error="ValueError: x", grid_index=1)  # a failed run: nulls
    for row in (ok, bad, dict(ok, grid_index=2)):
        outs.write(row)
    outs.close()
    assert sorted(p.name for p in pq_dir.iterdir()) == ["part-00000.parquet",
                                                        "part-00001.parquet"]
    table = ds.dataset(pq_dir).to_table()
    assert table.column("grid_index").to_pylist() == [0, 1, 2]
    assert table.column("E4_Wh").to_pylist() == [1.5, None, 1.5]
    assert table.schema.field("vehicle.m_v_kg").type == "double"
    csv_lines = (tmp_path / "runs.csv").read_text().splitlines()
    assert csv_lines[0].split(",")[-2:] == ["vehicle.m_v_kg", "grid_index"]
    assert len(csv_lines) == 4


def test_run_sweep_refuses_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="jobs: 0"):
        sweep.run_sweep([Scenario()], tmp_path, jobs=0)
    with pytest.raises(ValueError, match="not accepted with a scheduler"):
        sweep.run_sweep([Scenario()], tmp_path, jobs=2, scheduler="tcp://127.0.0.1:1")
    with pytest.raises(ValueError, match="engine"):
        sweep.run_sweep([Scenario()], tmp_path, engine="warp")


def test_a_second_sweep_on_the_same_directory_is_refused(tmp_path):
    with sweep._locked(tmp_path):
        with pytest.raises(sweep.SweepBusy, match="another sweep is writing there"):
            with sweep._locked(tmp_path):
                pass
