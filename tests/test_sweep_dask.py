"""Sweeps on Dask: a real scheduler and two workers on 127.0.0.1, a killed worker, an
interrupted and resumed sweep, and spec files refused before anything runs.

Every process is an ``ibev_msgs_py.procs.Child`` (own process group, logs in files) and is
stopped by the test that started it. Deadlines are sized for a busy two-core machine.
"""

import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from ibev_msgs_py import procs

BIN = Path(sys.executable).parent
#: A flat-cycle run is well under a second; a worker's first run loads the compiled loop.
SWEEP_TIMEOUT_S = 600.0
START_TIMEOUT_S = 180.0
#: Report fields that must be equal bit for bit (everything but the wall clock).


def _wait_for(cond, what, timeout_s, children=()):
    t_end = time.monotonic() + timeout_s
    while not cond():
        for c in children:
            assert c.running(), f"{c.name} ended while waiting for {what}\n{c.describe()}"
        assert time.monotonic() < t_end, (f"timeout after {timeout_s:g} s waiting for {what}\n"
                                          + "\n".join(c.describe() for c in children))
        time.sleep(0.1)


def _journal(out):
    path = Path(out) / "journal.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines()
            if line.endswith("}")]


def _rows(out):
    return [json.loads(line) for line in (Path(out) / "runs.jsonl").read_text().splitlines()]


class DaskCluster:
    """``dask scheduler`` and ``n`` single-thread ``dask worker`` processes on 127.0.0.1."""

    def __init__(self, base: Path, n_workers: int = 2):
        self.base = base
        self.file = base / "scheduler.json"
        self.scheduler = procs.Child(
            [BIN / "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
             "--no-dashboard", "--scheduler-file", self.file],
            log_dir=base / "logs", name="dask-scheduler", cwd=base)
        self.workers = []
        try:
            _wait_for(self.file.exists, "the scheduler file", START_TIMEOUT_S, [self.scheduler])
            _wait_for(lambda: "address" in self.file.read_text(), "the scheduler address",
                      START_TIMEOUT_S, [self.scheduler])
            self.address = json.loads(self.file.read_text())["address"]
            for i in range(n_workers):
                self.workers.append(self.start_worker(f"w{i}"))
            self.wait_workers(n_workers)
        except BaseException:
            self.stop()
            raise

    def start_worker(self, name):
        # no nanny: one process per worker, so a kill takes the worker down for good
        return procs.Child(
            [BIN / "dask", "worker", self.address, "--nthreads", "1", "--nworkers", "1",
             "--no-nanny", "--no-dashboard", "--name", name,
             "--local-directory", self.base / f"scratch-{name}"],
            log_dir=self.base / "logs", name=f"dask-worker-{name}", cwd=self.base)

    def wait_workers(self, n):
        from distributed import Client
        with Client(self.address, timeout="120s") as client:
            client.wait_for_workers(n, timeout=START_TIMEOUT_S)

    def worker_address(self, child):
        """The address a worker printed when it started (its log)."""
        for line in (child.stdout + child.stderr).splitlines():
            if "Start worker at:" in line:
                return line.split("Start worker at:")[1].strip()
        return None

    def stop(self):
        for w in self.workers:
            w.stop()
        self.scheduler.stop()


@pytest.fixture
def dask_cluster(tmp_path):
    cluster = DaskCluster(tmp_path / "cluster")
    yield cluster
    cluster.stop()


def _sim(args, tmp_path, name):
    return procs.Child([BIN / "ibev-sim", *map(str, args)], log_dir=tmp_path / "logs",
                       name=name, env=dict(os.environ, MPLBACKEND="Agg"))


def _spec(tmp_path, text, name="spec.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


SMALL_SPEC = """\
axes:
  model: [IMK-1, SMK-1]
  estimator: [kalman, none]
  seed: 0-1
base:
  cycle: flat
  noise: true
"""


def _blas_threads(address):
    """Each worker's BLAS pools (numpy's, then scipy's once loaded): threads per pool."""
    from distributed import Client

    def pools():
        from threadpoolctl import threadpool_info
        return sorted(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
    with Client(address, timeout="120s") as client:
        return client.run(pools)


@pytest.mark.slow
def test_scheduler_sweep_equals_the_serial_sweep_bit_for_bit(dask_cluster, tmp_path,
                                                             sweep_checks):
    from ibev_energy.offline.sweep_spec import load_spec
    spec = _spec(tmp_path, SMALL_SPEC)
    out = tmp_path / "out"
    before = _blas_threads(dask_cluster.address)
    child = _sim(["--sweep", "--spec", spec, "--out", out, "--scheduler",
                  dask_cluster.address, "--batch-s", "0"], tmp_path, "sweep")
    assert child.wait(SWEEP_TIMEOUT_S) == 0, child.describe()
    # every BLAS pool a run loaded (scipy's comes with its first run) is down to one thread
    after = _blas_threads(dask_cluster.address)
    assert all(n == [1, 1] for n in after.values()), after
    if (os.cpu_count() or 1) > 1:  # the counter-example: a worker's pool before its runs
        assert all(max(n) > 1 for n in before.values()), before
    scenarios = load_spec(spec).scenarios
    rows = _rows(out)
    assert [r["grid_index"] for r in rows] == list(range(len(scenarios)))
    assert [(r["model"], r["estimator"], r["seed"]) for r in rows] == [
        (sc.model, sc.estimator, sc.seed) for sc in scenarios]
    sweep_checks.assert_rows_equal_reports(rows, sweep_checks.serial_reports(scenarios))
    # both workers took part, and the JSON lines carry the resolved scenario and vehicles
    assert len({rec["worker"] for rec in _journal(out)}) == 2
    assert rows[0]["scenario"]["model"] == "IMK-1"
    assert rows[0]["vehicle_plant"]["vehicle"]["m_v_kg"] == 700.0
    import pyarrow.dataset as ds
    table = ds.dataset(out / "runs.parquet").to_table()
    assert table.column("E4_Wh").to_pylist() == [r["E4_Wh"] for r in rows]


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_costs_only_time(dask_cluster, tmp_path, sweep_checks):
    # NEDC runs (about 0.5 s each): the kill lands while most of the sweep is still to run
    spec = _spec(tmp_path, """\
axes:
  seed: 0-11
base:
  model: IMK-1
  cycle: nedc
  estimator: none
  noise: true
""")
    out = tmp_path / "out"
    victim = dask_cluster.workers[0]
    victim_address = dask_cluster.worker_address(victim)
    assert victim_address, victim.describe()
    child = _sim(["--sweep", "--spec", spec, "--out", out, "--scheduler",
                  dask_cluster.address, "--batch-s", "0"], tmp_path, "sweep")
    try:
        # kill the worker as soon as it has delivered a run: it holds its next one then
        _wait_for(lambda: any(r["worker"] == victim_address for r in _journal(out)),
                  "a run from the worker to kill", SWEEP_TIMEOUT_S, [child])
        done_before = len(_journal(out))
        os.killpg(victim.pid, signal.SIGKILL)
        victim.stop()
        assert child.wait(SWEEP_TIMEOUT_S) == 0, child.describe()
    finally:
        child.stop()
    assert done_before < 12, "the sweep ended before the kill; nothing was tested"
    journal = _journal(out)
    keys = [r["run_key"] for r in journal]
    assert len(keys) == len(set(keys)) == 12
    rows = _rows(out)
    assert [r["seed"] for r in rows] == list(range(12))
    assert all(r["error"] == "" for r in rows)
    # everything after the kill came from the survivor
    assert {r["worker"] for r in journal[done_before + 1:]} <= {
        dask_cluster.worker_address(dask_cluster.workers[1])}
    from ibev_energy.offline.sweep_spec import load_spec
    serial = sweep_checks.serial_reports(load_spec(spec).scenarios)
    sweep_checks.assert_rows_equal_reports(rows, serial)


@pytest.mark.slow
def test_an_interrupted_sweep_resumed_runs_only_what_was_missing(tmp_path):
    spec = _spec(tmp_path, """\
axes:
  seed: 0-7
  vehicle.m_v_kg: [650, 750]
base:
  model: IMK-1
  cycle: nedc
  estimator: none
""")
    out = tmp_path / "out"
    args = ["--sweep", "--spec", spec, "--out", out, "--jobs", "2", "--batch-s", "0"]
    first = _sim(args, tmp_path, "sweep-1")
    try:
        _wait_for(lambda: len(_journal(out)) >= 2, "two finished runs", SWEEP_TIMEOUT_S,
                  [first])
    finally:
        # the whole group at once (the sweep and its local workers), as a power cut would
        try:
            os.killpg(first.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        first.stop()
    before = (out / "journal.jsonl").read_bytes()
    before = before[:before.rfind(b"\n") + 1]
    done = before.count(b"\n")
    assert 2 <= done < 16, f"{done} runs before the interruption"
    # a record cut short by the kill: the resumed sweep cuts it off and runs that run again
    with open(out / "journal.jsonl", "ab") as f:
        f.write(b'{"run_key": "0123')
    second = _sim(args, tmp_path, "sweep-2")
    assert second.wait(SWEEP_TIMEOUT_S) == 0, second.describe()
    assert f"{done} of 16 runs already in" in second.stderr, second.describe()
    assert "bytes of an unfinished last line" in second.stderr
    assert f"sweep: {16 - done} runs in" in second.stderr
    after = (out / "journal.jsonl").read_bytes()
    assert after.startswith(before)  # earlier records kept as they were
    journal = _journal(out)
    assert len(journal) == 16 == len({r["run_key"] for r in journal})
    rows = _rows(out)
    assert [(r["seed"], r["vehicle.m_v_kg"]) for r in rows] == [
        (s, m) for s in range(8) for m in (650.0, 750.0)]
    assert all(r["error"] == "" for r in rows)
    # the figures of the finished sweep: one per swept parameter (the seed is a replicate)
    assert sorted(p.name for p in (out / "plots").iterdir()) == ["vehicle.m_v_kg.png"]
    assert "sweep plots (energy and drive quality against each swept parameter): 1 in" \
        in second.stderr, second.describe()
    # the same command once more runs nothing (and, with --no-plots, draws nothing)
    for png in (out / "plots").iterdir():
        png.unlink()
    third = _sim(args + ["--no-plots"], tmp_path, "sweep-3")
    assert third.wait(SWEEP_TIMEOUT_S) == 0, third.describe()
    assert "16 of 16 runs already in" in third.stderr
    assert list((out / "plots").iterdir()) == [] and "sweep plots" not in third.stderr
    assert (out / "journal.jsonl").read_bytes() == after
    assert _rows(out) == rows


@pytest.mark.parametrize("text,needle", [
    ("axes:\n  modles: [IMK-1]\n",
     "axes.modles: not accepted; accepted: model, plant, cycle"),
    ("axes:\n  vehicle.m_v_kg: {min: 900, max: 600, num: 3}\n",
     "axes.vehicle.m_v_kg: min 900 > max 600; accepted min <= max"),
    ("sample:\n  n: 4\n  params:\n    vehicle.c_d: {min: 0.4, max: 0.3}\n",
     "sample.params.vehicle.c_d: min 0.4 > max 0.3; accepted min <= max"),
    ("axes:\n  vehicle.mass_kg: [700, 800]\n",
     "axes.vehicle.mass_kg: 'vehicle.mass_kg' is not a parameter of vehicle "
     "'molina_itb3_liion'; accepted: motor.k_t_nm_per_a"),
    ("base:\n  motor.k_e_vs_per_rad: 0.08\n",
     "base.motor.k_e_vs_per_rad: 'motor.k_e_vs_per_rad' is derived"),
    ("axes:\n  vehicle.k_d: [0.4]\n", "axes.vehicle.k_d: 'vehicle.k_d' is computed from"),
])
def test_a_bad_spec_is_refused_before_anything_runs(tmp_path, capsys, text, needle):
    from ibev_energy.offline import sim_cli
    spec = _spec(tmp_path, text)
    out = tmp_path / "out"
    rc = sim_cli.main(["--sweep", "--spec", str(spec), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_spec_does_not_mix_with_the_axis_options(tmp_path, capsys):
    from ibev_energy.offline import sim_cli
    spec = _spec(tmp_path, SMALL_SPEC)
    with pytest.raises(SystemExit) as exc:
        sim_cli.main(["--sweep", "--spec", str(spec), "--models", "IMK-1"])
    assert exc.value.code == 2
    assert "--spec: not accepted with --models" in capsys.readouterr().err


def test_vehicle_option_runs_one_run_on_a_vehicle_file(heavy_vehicle, capsys):
    from ibev_energy.offline import sim_cli
    from ibev_plant.params import DATA_DIR
    heavy = heavy_vehicle

    def run(*extra):
        assert sim_cli.main(["--model", "IMK-1", "--cycle", "flat", "--json", "--quiet",
                             *extra]) == 0
        return json.loads(capsys.readouterr().out)

    nominal, heavy_rep = run(), run("--vehicle", str(heavy))
    same = run("--vehicle", str(DATA_DIR / "molina_itb3_liion.yaml"))
    assert same["E4_Wh"] == nominal["E4_Wh"]  # the default file is the default vehicle
    # 15 s of the flat profile at the drive's current limit: the heavier car gets less far
    assert heavy_rep["distance_km"] < nominal["distance_km"]
    assert heavy_rep["E4_Wh"] != nominal["E4_Wh"]
    assert len({nominal["params_sha256"], heavy_rep["params_sha256"]}) == 2
    rc = sim_cli.main(["--model", "IMK-2", "--cycle", "flat", "--vehicle", str(heavy)])
    assert rc == 2
    assert "needs a leadacid vehicle" in capsys.readouterr().err
    assert math.isfinite(heavy_rep["E4_Wh"])


def test_the_throughput_benchmark_pairs_its_rounds_and_agrees_bit_for_bit(tmp_path):
    """A smoke run of benchmarks/sweep_throughput.py (6 runs, 2 rounds): each round's local
    sweep and serial sweep give a ratio, the headline is their median, and every way of
    running gives the serial energies (the figures are the benchmark's business)."""
    root = Path(__file__).resolve().parents[1]
    out = procs.run([sys.executable, "benchmarks/sweep_throughput.py", "--runs", "6",
                     "--rounds", "2", "--out", str(tmp_path)], 600.0, cwd=root)
    assert out.returncode == 0, out.describe()
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["rounds"] == 2 and res["energies_equal"] is True, res
    assert res["failed"] == {"serial": 0, "local": 0, "scheduler": 0}, res
    ratios = res["ratio_local_vs_serial_rounds"]
    assert ratios == [s / l for s, l in zip(res["serial_s_rounds"], res["local_s_rounds"])]
    assert res["ratio_local_vs_serial"] == pytest.approx(sum(ratios) / 2)  # median of two
    assert res["local_workers"] == "forked" and len(res["peak_rss_mb_local_workers"]) == 2
    for key in ("serial_runs_per_s", "local_runs_per_s", "scheduler_runs_per_s",
                "ratio_scheduler_vs_serial"):
        assert res[key] > 0, key
