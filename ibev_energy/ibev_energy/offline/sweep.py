"""``ibev-sim --sweep``: many closed-loop runs on a Dask cluster, resumable, in grid order.

Where the runs go
-----------------
Without an address a sweep starts a local cluster on this machine: ``jobs`` worker processes,
one thread each, forked from this process once it has imported and loaded everything a run
needs (:func:`warm_for_runs`), then a scheduler in this process (:func:`forked_cluster`). A
forked worker starts its first task at once; a spawned one would first pay 2-3 s of CPU for
imports and the compiled loop. Forking is safe only while this process has no thread but the
main one (another thread may hold a lock that the child then waits on forever), so the
workers are forked before the scheduler starts its event-loop thread; where a thread already
runs, or off Linux, the sweep spawns a ``distributed.LocalCluster`` instead and says why
(:func:`fork_unavailable`, :func:`spawned_cluster`). A forked worker that dies is replaced by
a spawned one. With ``scheduler="tcp://HOST:PORT"`` a sweep runs on that cluster
(``dask scheduler`` plus any number of ``dask worker``). Runs are grouped into tasks
of consecutive grid runs, about :data:`BATCH_S` seconds of estimated work each and at least
:data:`TASKS_PER_WORKER` tasks per worker thread: Dask's per-task cost (about 1 ms) is then
below 1 % of even the shortest runs (a flat-cycle run is 0.1-0.3 s, mostly the
linearization and design; an NEDC run 0.4-1.5 s), a killed worker loses at most one task,
and the last tasks of a sweep are short enough to spread over every worker.

What is written
---------------
In ``out_dir``:

* ``journal.jsonl``: the durable record, one JSON line per finished run in the order runs
  finish, keyed by ``run_key`` (:func:`run_key`: SHA-256 of the resolved scenario, both
  resolved vehicles, the cycle file's bytes, the engine and the code version). A sweep
  started again on the same ``out_dir`` skips every key already there and runs only the
  rest; a key is appended once, so nothing is duplicated. A crash can leave half a line at
  the end: it is cut off when the journal is next opened (that run is run again).
* ``runs.jsonl``, ``runs.csv`` and the Parquet dataset ``runs.parquet/`` (``part-NNNNN.parquet``
  files of :data:`PARQUET_PART_ROWS` rows): every run of this sweep in grid order, whatever
  the number of workers or the order in which runs finish. They are rewritten from the journal
  and the new results at every start and written as the grid-order prefix grows, so an
  interrupted sweep leaves a prefix, and a resumed one the complete set. Parquet parts are
  written to a hidden temporary file and renamed, so the dataset only ever holds whole files.

Each row holds the report (:data:`ibev_energy.offline.runner.REPORT_KEYS`), ``error`` (empty on
success), ``run_key``, ``vehicle``, ``design``, one column per varied vehicle parameter and
``grid_index``; the JSON lines also hold the full scenario and both resolved parameter sets.
A run that raises is recorded with its error (in the journal too: the same run fails the same
way) and the sweep goes on. A task lost with its workers (Dask gives up on a task after its
workers died three times) or a worker running other code than this process gives rows with
the error but no journal entry, so the next start tries those runs again.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import functools
import hashlib
import json
import logging
import math
import os
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, TextIO, Tuple

from ibev_energy.metrics.drive_quality import SWEEP_COLUMNS, sweep_columns
from ibev_energy.offline.runner import (ENGINES, REPORT_KEYS, Scenario, run_scenario, scenario_dict,
                                        scenario_fields, vehicle_params)
from ibev_energy.offline.scenario import plain_json, plain_params, scenario_identity
from ibev_msgs_py import catalogue, jsonio, provenance
from ibev_msgs_py.jsonio import json_safe  # noqa: F401 (re-exported)

#: Columns of every row besides the varied parameters (CSV and Parquet order).
CSV_COLUMNS = REPORT_KEYS + SWEEP_COLUMNS + ("error", "run_key", "vehicle", "design")
#: Longest task (estimated seconds of runs); tasks shrink towards the end of a sweep.
BATCH_S = 1.0
#: A task holds at most the remaining estimated work over this many tasks per worker
#: thread: the last tasks get shorter, down to one run, so every worker finishes close
#: to the same time (and a dying worker loses little).
TASKS_PER_WORKER = 4
#: Cost model of a run for batching: build (linearize, design, filter) + per control step,
#: by engine. Measured on the 2-core machine: build 0.01 s for a new vehicle, a control
#: step 0.8-1.4 us in the compiled loop (SMK-1..IMK-4) and 30-33 us in the reference one.
EST_BUILD_S = 0.01
EST_STEP_S = {"fast": 1.0e-6, "reference": 32e-6}
JOURNAL = "journal.jsonl"
PARQUET_DIR = "runs.parquet"
PARQUET_PART_ROWS = 1000
#: Seconds between fsyncs of the journal (a flush per line; the sync bounds a power loss).
FSYNC_S = 2.0
#: Seconds to wait for the first worker of an external cluster before saying so.
WORKER_WAIT_S = 60.0
#: Seconds to keep trying to reach an external scheduler.
CONNECT_TIMEOUT_S = 30.0
#: Seconds for the forked local workers to join their scheduler (a busy machine).
FORK_START_TIMEOUT_S = 120.0
#: Seconds the forked local workers have to leave at the end before they are killed.
FORK_STOP_TIMEOUT_S = 30.0
#: Dask settings of a local cluster (its scheduler and workers). Each periodic callback
#: wakes a worker's event loop, which takes the GIL from the run and, with the scheduler,
#: a core from the other worker: with Dask's defaults (a stack sample every 10 ms, a tick
#: every 20 ms, system and memory monitors every 0.5 and 0.1 s) a 1-worker run made
#: ~650 context switches/s, and on 2 cores 200 NEDC runs took 15.0-15.3 s; with these,
#: ~45/s and 14.4 s (mean run 127 ms, not 133). Assumed harmless: a local sweep has no
#: dashboard to show the profile or the monitors, and its runs use ~130 MB, so a memory
#: check every second is soon enough. No HTTP routes either: without a dashboard they
#: serve nothing, and importing them (the Prometheus one looks for a client library) cost
#: each worker ~0.15 s before its first task. An external cluster keeps its own settings.
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.http.routes": [],
    "distributed.scheduler.http.routes": [],
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
}

#: The parts of a run's identity that many runs share (serialised once per sweep).
_VEHICLE_PARTS = ("vehicle_design", "vehicle_plant")
#: The nested parts of a JSON line (not in CSV or Parquet, not in run_sweep's return).
_NESTED = ("scenario", "vehicle_design", "vehicle_plant")
_STR_COLUMNS = {"model", "design_model", "plant", "cycle", "estimator", "controller", "engine",
                "code_commit", "package_versions", "params_sha256", "error", "run_key",
                "vehicle", "design"}
_BOOL_COLUMNS = {"noise", "code_dirty"}
_INT_COLUMNS = {"seed", "steps", "grid_index", "dq_band_excursions"}


class SweepBusy(RuntimeError):
    """Another sweep is writing the same output directory."""


def dumps_report(report: Dict[str, Any]) -> str:
    """One report as a single strict-JSON line (key order kept)."""
    return jsonio.dumps(report, indent=None)


def grid(base: Scenario, models: Sequence[str], cycles: Sequence[str],
         estimators: Sequence[str], seeds: Sequence[int]) -> List[Scenario]:
    """The scenarios of a command-line sweep (models x cycles x estimators x seeds, seeds
    fastest), validated (a bad name fails before anything runs)."""
    from ibev_energy.offline.sweep_spec import cli_sweep
    return list(cli_sweep(base, models, cycles, estimators, seeds).scenarios)


# ------------------------------------------------------------------------------------------
# Keys
# ------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def code_identity() -> Dict[str, Any]:
    """The code a result depends on: commit, dirty flag, a hash of the uncommitted changes
    of tracked files (a dirty checkout is not its commit) and the package versions."""
    code = provenance.code_version()
    diff = None
    if code["dirty"]:
        try:
            out = subprocess.run(["git", "-C", code["source"], "diff", "HEAD", "--binary"],
                                 capture_output=True, timeout=provenance.GIT_TIMEOUT_S,
                                 check=True)
            diff = hashlib.sha256(out.stdout).hexdigest()
        except (OSError, subprocess.SubprocessError):
            diff = "unknown"
    return {"commit": code["commit"], "dirty": code["dirty"], "diff_sha256": diff,
            "packages": provenance.package_versions()}


def run_key(scenario: Scenario, engine: str, code: Dict[str, Any],
            cache: Optional[dict] = None) -> str:
    """Content hash of one run: :func:`~ibev_energy.offline.scenario.scenario_identity`
    (the resolved scenario, both resolved vehicles, a cycle file's bytes), the engine and
    ``code`` (:func:`code_identity`). ``cache`` (a dict kept for one sweep) saves converting
    shared parameter sets and reading a cycle file again.
    """
    doc = dict(scenario_identity(scenario, cache), engine=engine, code=code)
    if cache is None:
        return hashlib.sha256(provenance.canonical_json(doc).encode()).hexdigest()
    # the same text as canonical_json(doc), its largest parts (the two vehicles, shared
    # by many runs) serialised once per cache: sorted keys, each value's canonical JSON
    parts = []
    for k in sorted(doc):
        v = doc[k]
        text = plain_json(v, cache) if k in _VEHICLE_PARTS else provenance.canonical_json(v)
        parts.append(f"{json.dumps(k)}:{text}")
    return hashlib.sha256(("{" + ",".join(parts) + "}").encode()).hexdigest()


# ------------------------------------------------------------------------------------------
# Journal and outputs
# ------------------------------------------------------------------------------------------

class Journal:
    """The append-only record of finished runs (``journal.jsonl``), keyed by ``run_key``.

    Opening reads what is there: a last line without its newline (a write cut short) is cut
    off the file, a line that is not a JSON record is skipped (counted in ``bad_lines``),
    and a key seen twice keeps its first record. Appending writes one whole line per run and
    flushes it; the file is synced every :data:`FSYNC_S` and on close.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.records: Dict[str, Dict[str, Any]] = {}
        self.bad_lines = 0
        self.cut_bytes = 0
        if self.path.exists():
            data = self.path.read_bytes()
            end = data.rfind(b"\n") + 1
            if end < len(data):
                self.cut_bytes = len(data) - end
                with open(self.path, "r+b") as f:
                    f.truncate(end)
            for line in data[:end].splitlines():
                rec = self._parse(line)
                if rec is None:
                    self.bad_lines += 1 if line.strip() else 0
                else:  # the report is all a sweep needs of an old record (memory)
                    self.records.setdefault(rec["run_key"], {"report": rec["report"]})
        self._f = open(self.path, "ab")
        self._synced = time.monotonic()

    @staticmethod
    def _parse(line: bytes) -> Optional[Dict[str, Any]]:
        import json
        try:
            rec = json.loads(line)
        except ValueError:
            return None
        if not isinstance(rec, dict) or not isinstance(rec.get("run_key"), str) \
                or not isinstance(rec.get("report"), dict):
            return None
        return rec

    def append(self, record: Dict[str, Any]) -> None:
        key = record["run_key"]
        if key in self.records:
            return  # delivered twice (a rescheduled task): the first stays
        self._f.write((dumps_report(record) + "\n").encode())
        self._f.flush()
        self.records[key] = {"report": record["report"]}
        if time.monotonic() - self._synced > FSYNC_S:
            os.fsync(self._f.fileno())
            self._synced = time.monotonic()

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()


def parquet_schema(columns: Sequence[str]):
    """Arrow schema of a sweep's rows (fixed, so a part of failed runs has the same types)."""
    import pyarrow as pa
    out = []
    for c in columns:
        if c in _STR_COLUMNS:
            t = pa.string()
        elif c in _BOOL_COLUMNS:
            t = pa.bool_()
        elif c in _INT_COLUMNS:
            t = pa.int64()
        else:
            t = pa.float64()
        out.append(pa.field(c, t))
    return pa.schema(out)


class OrderedOutputs:
    """``runs.jsonl``, ``runs.csv`` and ``runs.parquet/``, written row by row in grid order.

    Parameters
    ----------
    out_dir : Path
    columns : sequence of str
        CSV and Parquet columns (:data:`CSV_COLUMNS`, the varied parameters, ``grid_index``).
    stream : text stream, optional
        Echo of every JSON line (``ibev-sim --sweep --json``).
    """

    def __init__(self, out_dir: Path, columns: Sequence[str], stream: Optional[TextIO] = None):
        self.columns = list(columns)
        self.stream = stream
        self._fj = open(out_dir / "runs.jsonl", "w", encoding="utf-8")
        self._fc = open(out_dir / "runs.csv", "w", encoding="utf-8", newline="")
        self._csv = csv.DictWriter(self._fc, fieldnames=self.columns, extrasaction="ignore")
        self._csv.writeheader()
        self._fc.flush()
        self.parquet_dir = out_dir / PARQUET_DIR
        self.parquet_dir.mkdir(exist_ok=True)
        for old in self.parquet_dir.iterdir():  # this sweep's dataset replaces the last one
            if old.name.startswith(("part-", ".part-")):
                old.unlink()
        self._schema = parquet_schema(self.columns)
        self._buffer: List[Dict[str, Any]] = []
        self._parts = 0

    def write(self, row: Dict[str, Any]) -> None:
        line = dumps_report(row)
        self._fj.write(line + "\n")
        self._fj.flush()
        self._csv.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in self.columns})
        self._fc.flush()
        if self.stream is not None:
            self.stream.write(line + "\n")
            self.stream.flush()
        self._buffer.append({k: row.get(k) for k in self.columns})
        if len(self._buffer) >= PARQUET_PART_ROWS:
            self._flush_parquet()

    def _flush_parquet(self) -> None:
        if not self._buffer:
            return
        import pyarrow as pa
        import pyarrow.parquet as pq
        table = pa.Table.from_pylist(self._buffer, schema=self._schema)
        name = f"part-{self._parts:05d}.parquet"
        tmp = self.parquet_dir / f".{name}.tmp"  # hidden: dataset readers skip it
        pq.write_table(table, tmp)
        os.replace(tmp, self.parquet_dir / name)
        self._parts += 1
        self._buffer = []

    def close(self) -> None:
        self._flush_parquet()
        self._fj.close()
        self._fc.close()


@contextlib.contextmanager
def _locked(out_dir: Path) -> Iterator[None]:
    """Hold ``out_dir/.sweep.lock``: two sweeps never write one directory."""
    f = open(out_dir / ".sweep.lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise SweepBusy(f"--out {out_dir}: another sweep is writing there; accepted a "
                        f"directory no running sweep uses") from None
    try:
        yield
    finally:
        f.close()


# ------------------------------------------------------------------------------------------
# Tasks
# ------------------------------------------------------------------------------------------

def error_report(scenario: Scenario, engine: str, error: str) -> Dict[str, Any]:
    """The row of a run without a result: its scenario fields and the error."""
    dm, pl = scenario.resolved()
    rep: Dict[str, Any] = {k: None for k in REPORT_KEYS}
    rep.update(model=scenario.model, design_model=dm, plant=pl, cycle=scenario.cycle,
               estimator=scenario.estimator, controller=scenario.controller,
               noise=bool(scenario.noise), seed=int(scenario.seed),
               rate_hz=float(scenario.rate_hz), engine=engine)
    # the run built nothing: the hash covers the scenario alone
    rep.update(provenance.report_fields({"scenario": scenario_fields(scenario)}))
    rep["error"] = error
    return rep


def _worker_address() -> str:
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"


#: This worker process's limit of the BLAS thread pools, once set (threadpoolctl).
_BLAS_LIMIT: List[Any] = []


def _one_blas_thread() -> None:
    """Limit this worker process's BLAS thread pools (numpy's and scipy's OpenBLAS) to one
    thread, once per process.

    A worker is one thread by design; the pools (one thread per core) spin between the
    small matrix calls of a run and take the other workers' cores. Measured on 2 cores,
    200 NEDC runs: forked workers with the pools 0.89x serial, with one thread 1.35x; two
    ``dask worker`` processes whose scipy pool was left at two threads 1.00-1.05x, limited
    1.66x; a run's results are the same bit for bit (the matrices are too small to be split).
    """
    if not _BLAS_LIMIT:
        from threadpoolctl import threadpool_limits
        from ibev_energy.offline.scenario import import_cores
        # a pool is limited only if its library is loaded: scipy's comes with scipy.linalg,
        # which a spawned or external worker loads in its first run (then it spun on)
        import_cores()
        _BLAS_LIMIT.append(threadpool_limits(limits=1))


def run_batch(items: Sequence[Tuple[str, Scenario]], engine: str,
              code: Dict[str, Any]) -> Dict[str, Any]:
    """One task: run each ``(run_key, scenario)`` in turn (on a worker, or in-process).

    Returns ``{"worker": address, "rows": [(run_key, report, journal), ...]}``: ``report``
    JSON-safe with ``error`` ('' on success); ``journal`` False where the result must not be
    kept (this worker's code differs from ``code``, the code the keys were made with).
    """
    here = code_identity()
    where = _worker_address()
    if not where.startswith("pid "):  # on a Dask worker, not in the sweep's own process
        _one_blas_thread()
    if here != code:
        msg = (f"code version mismatch: worker {where} runs commit {here['commit']} "
               f"(dirty {here['dirty']}), the sweep's keys are for {code['commit']} "
               f"(dirty {code['dirty']}); install the same code on every worker")
        return {"worker": where,
                "rows": [(k, json_safe(error_report(sc, engine, msg)), False) for k, sc in items]}
    rows = []
    for key, sc in items:
        try:
            rep = run_scenario(sc, engine=engine).report
            rep["error"] = ""
        except Exception as exc:  # recorded, the sweep goes on
            rep = error_report(sc, engine, f"{type(exc).__name__}: {exc}")
        rows.append((key, json_safe(rep), True))
    return {"worker": where, "rows": rows}


@functools.lru_cache(maxsize=256)
def _cycle_duration_s(cycle: str) -> Optional[float]:
    from ibev_profiles.cycles import load_cycle
    try:
        return float(load_cycle(cycle).duration_s)
    except (ValueError, OSError):
        return None


def estimate_s(scenario: Scenario, engine: str = "fast") -> float:
    """Rough seconds of one run for batching (build plus steps; not a promise)."""
    dur = _cycle_duration_s(scenario.cycle)
    steps = 0.0 if dur is None else dur * float(scenario.rate_hz)
    return EST_BUILD_S + EST_STEP_S[engine] * steps


def plan_batches(items: Sequence[Tuple[str, Scenario]], threads: int,
                 batch_s: float = BATCH_S, engine: str = "fast"
                 ) -> List[List[Tuple[str, Scenario]]]:
    """Consecutive runs grouped into tasks, shorter towards the end (guided scheduling).

    A task closes once its estimated seconds reach ``batch_s`` or the estimated seconds
    of all the runs from its start on, divided by :data:`TASKS_PER_WORKER` x ``threads``.
    Dask runs tasks in the order they are submitted, so the short ones come last and the
    workers run out of work together: long tasks keep Dask's overhead low (each costs
    the sweep process a few ms), the short last ones keep a core from idling at the end.

    Parameters
    ----------
    items : sequence of (str, Scenario)
        ``(run_key, scenario)`` in grid order.
    threads : int
        Worker threads of the cluster.
    batch_s : float
        Longest task, estimated seconds (0: one run per task).
    engine : {"fast", "reference"}
        The runs' engine (its cost model, :data:`EST_STEP_S`).

    Returns
    -------
    list of list of (str, Scenario)
        The tasks; their concatenation is ``items``.
    """
    catalogue.accepted("engine", engine, ENGINES)
    costs = [estimate_s(sc, engine) for _, sc in items]
    left_s = math.fsum(costs)
    share = TASKS_PER_WORKER * max(1, int(threads))
    out: List[List[Tuple[str, Scenario]]] = []
    cur: List[Tuple[str, Scenario]] = []
    cost = 0.0
    target = min(batch_s, left_s / share)
    for item, c in zip(items, costs):
        cur.append(item)
        cost += c
        if cost >= target:
            out.append(cur)
            left_s -= cost
            cur, cost = [], 0.0
            target = min(batch_s, left_s / share)
    if cur:
        out.append(cur)
    return out


def default_jobs() -> int:
    """The cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (not Linux)
        return os.cpu_count() or 1


@contextlib.contextmanager
def connect(scheduler: Optional[str], jobs: Optional[int], note,
            engine: str = "fast") -> Iterator[Tuple[Any, int]]:
    """A Dask client and its worker threads, closed on exit (a local cluster's workers too).

    Parameters
    ----------
    scheduler : str or None
        ``tcp://HOST:PORT`` of a running scheduler; None: a local cluster of ``jobs``
        single-thread workers, forked from this process (:func:`forked_cluster`) or, where
        that cannot be done safely, spawned by a ``distributed.LocalCluster``
        (:func:`spawned_cluster`; ``note`` says why).
    jobs : int or None
        Local worker processes (default: the usable cores).
    note : callable(str)
        Where a message for the user goes.
    engine : {"fast", "reference"}
        The engine of the runs, loaded in this process before forking.

    Yields
    ------
    (distributed.Client, int)
        The client and the number of worker threads.
    """
    from distributed import Client
    if scheduler:
        client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        try:
            try:
                client.wait_for_workers(1, timeout=WORKER_WAIT_S)
            except TimeoutError:
                note(f"no worker on {scheduler} after {WORKER_WAIT_S:g} s; the runs wait "
                     f"for workers to join")
            yield client, max(1, sum(client.nthreads().values()))
        finally:
            client.close()
        return
    import dask
    n = int(jobs or default_jobs())
    tracker_was_running = _resource_tracker_pid() is not None
    try:
        why = fork_unavailable()
        if why is None:
            warm_for_runs(engine)
            why = fork_unavailable()  # an import could have started a thread
        # set before the fork (the children inherit it) and kept for spawned replacements
        with dask.config.set(LOCAL_CLUSTER_CONFIG):
            if why is None:
                with forked_cluster(n, note) as client:
                    yield client, n
            else:
                note(f"sweep: local workers spawned, not forked: {why}")
                with spawned_cluster(n) as client:
                    yield client, n
    finally:
        if not tracker_was_running:
            _stop_resource_tracker()


# ------------------------------------------------------------------------------------------
# Local clusters
# ------------------------------------------------------------------------------------------

def fork_unavailable() -> Optional[str]:
    """Why local workers cannot be forked from this process now; None when they can.

    A forked child holds only the thread that forked it. Any other thread may have held a
    lock at that moment (an event loop, a logging handler, an allocator), and the child then
    waits on it forever; so this process must have no thread but the main one.

    Returns
    -------
    str or None
        The reason (the platform, the missing start method, or the threads by name).
    """
    import multiprocessing
    import threading
    if not sys.platform.startswith("linux"):
        return f"platform {sys.platform!r}; forked workers are made on Linux only"
    if "fork" not in multiprocessing.get_all_start_methods():
        return "the 'fork' start method is not available"
    if threading.current_thread() is not threading.main_thread():
        return f"called from thread {threading.current_thread().name!r}, not the main thread"
    others = [t.name for t in threading.enumerate() if t is not threading.main_thread()]
    if others:
        return (f"{len(others)} thread(s) besides the main one run in this process "
                f"({', '.join(sorted(others))}); forking needs the main thread alone")
    return None


def warm_for_runs(engine: str) -> None:
    """Import and load in this process all that a run needs, so that a forked worker
    starts its first task at once.

    ``engine="fast"`` runs one short untimed run (``fastloop.warm_up``): it loads the
    compiled loop and the kernels only the first run reaches (the estimation-error and
    drive-quality ones, the report's provenance). ``distributed`` is imported here too.

    Parameters
    ----------
    engine : {"fast", "reference"}
        The engine of the sweep's runs.
    """
    import distributed  # noqa: F401 (inherited by the workers)
    from ibev_energy.offline.scenario import import_cores
    catalogue.accepted("engine", engine, ENGINES)
    import_cores()
    if engine == "fast":
        from ibev_energy.offline import fastloop
        fastloop.warm_up()


@contextlib.contextmanager
def spawned_cluster(n: int) -> Iterator[Any]:
    """A ``distributed.LocalCluster`` of ``n`` single-thread worker processes started by
    Dask (fresh interpreters: each imports and loads everything again), and its client.

    Parameters
    ----------
    n : int
        Worker processes.

    Yields
    ------
    distributed.Client
    """
    from distributed import Client, LocalCluster
    with _workers_ignore_sigint():
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


@dataclasses.dataclass
class ForkedWorker:
    """One local worker forked from this process.

    Attributes
    ----------
    process : multiprocessing.Process
        The child (``process.pid``).
    conn : multiprocessing.connection.Connection
        This process's end of the child's pipe: the scheduler address goes down it; closing
        it tells the worker to leave (as this process ending does).
    """

    process: Any
    conn: Any


@contextlib.contextmanager
def forked_cluster(n: int, note) -> Iterator[Any]:
    """``n`` single-thread workers forked from this (warm, single-threaded) process, a
    scheduler in this process, and a client of it; all closed on exit.

    The workers are forked first, while this process has one thread; then the scheduler
    starts (its event loop thread) and its address goes down each worker's pipe. On exit,
    however it comes (end, exception, KeyboardInterrupt), the client closes, every worker
    is told to leave and joined (killed after :data:`FORK_STOP_TIMEOUT_S`), and then the
    scheduler closes. A worker that dies during the sweep is replaced by a spawned one
    (:func:`_replace_dead_workers`).

    Parameters
    ----------
    n : int
        Worker processes (one thread each).
    note : callable(str)
        Where a message for the user goes (a replaced worker).

    Yields
    ------
    distributed.Client
    """
    from distributed import Client, LocalCluster
    workers = fork_workers(n)
    cluster = client = None
    try:
        # no worker of its own (n_workers=0); its spec spawns replacements (scale)
        cluster = LocalCluster(n_workers=0, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        for w in workers:
            w.conn.send(cluster.scheduler_address)
        client = Client(cluster)
        wait_for_forked_workers(client, workers, FORK_START_TIMEOUT_S)
        with _replace_dead_workers(workers, cluster, note):
            yield client
    finally:
        if client is not None:
            client.close()
        stop_forked_workers(workers, FORK_STOP_TIMEOUT_S)
        if cluster is not None:
            cluster.close()


def fork_workers(n: int) -> List[ForkedWorker]:
    """Fork ``n`` worker processes from this process (SIGINT ignored in them); each waits
    for a scheduler address on its pipe (:func:`_forked_worker_main`).

    Parameters
    ----------
    n : int
        Workers to fork, >= 1. The caller checks first that forking is safe
        (:func:`fork_unavailable`).

    Returns
    -------
    list of ForkedWorker
        Started; on an error here the ones already forked are stopped.
    """
    import multiprocessing
    if n < 1:
        raise ValueError(f"n: {n!r}, accepted an integer >= 1")
    ctx = multiprocessing.get_context("fork")
    workers: List[ForkedWorker] = []
    try:
        with _workers_ignore_sigint():
            for i in range(n):
                reader, writer = ctx.Pipe(duplex=False)
                # the child closes every write end it inherits, so that each worker sees
                # the end of its pipe as soon as this process closes its end or dies
                ends = [w.conn for w in workers] + [writer]
                proc = ctx.Process(target=_forked_worker_main, args=(reader, ends, i),
                                   name=f"ibev-sweep-worker-{i}", daemon=True)
                proc.start()
                reader.close()
                workers.append(ForkedWorker(proc, writer))
    except BaseException:
        stop_forked_workers(workers, FORK_STOP_TIMEOUT_S)
        raise
    return workers


def wait_for_forked_workers(client, workers: Sequence[ForkedWorker], timeout_s: float) -> None:
    """Return once every forked worker has joined ``client``'s scheduler.

    Parameters
    ----------
    client : distributed.Client
    workers : sequence of ForkedWorker
    timeout_s : float
        Seconds to wait in all.

    Raises
    ------
    RuntimeError
        A worker ended first (its pid and exit code named), or ``timeout_s`` passed.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        for w in workers:
            if not w.process.is_alive():
                raise RuntimeError(f"forked sweep worker pid {w.process.pid} ended with exit "
                                   f"code {w.process.exitcode} before joining the scheduler")
        left_s = deadline - time.monotonic()
        if left_s <= 0:
            raise RuntimeError(f"{len(client.nthreads())} of {len(workers)} forked sweep "
                               f"workers joined the scheduler in {timeout_s:g} s")
        try:  # in slices, to notice a worker that died meanwhile
            client.wait_for_workers(len(workers), timeout=min(1.0, left_s))
            return
        except TimeoutError:
            continue


def stop_forked_workers(workers: Sequence[ForkedWorker], timeout_s: float) -> None:
    """Tell every forked worker to leave, join each within ``timeout_s`` in all, and kill
    (SIGKILL) and reap the ones still there.

    Parameters
    ----------
    workers : sequence of ForkedWorker
    timeout_s : float
        Seconds all the workers have, together, to leave by themselves.
    """
    for w in workers:
        w.conn.close()  # the end of its pipe: the worker closes itself
    deadline = time.monotonic() + timeout_s
    for w in workers:
        w.process.join(max(0.0, deadline - time.monotonic()))
    for w in workers:
        if w.process.exitcode is None:
            w.process.kill()
            w.process.join()


@contextlib.contextmanager
def _replace_dead_workers(workers: Sequence[ForkedWorker], cluster, note) -> Iterator[None]:
    """While the sweep runs, replace a forked worker that dies by one spawned through
    ``cluster`` (a Nanny restarts that one in turn).

    Without it the sweep could hang: Dask reschedules a dead worker's task, and with no
    worker left it waits for one forever. A forked worker cannot be forked again now (this
    process has threads); a spawned one is a fresh interpreter. A task that kills every
    worker it lands on still ends as Dask's KilledWorker error after three deaths.

    Parameters
    ----------
    workers : sequence of ForkedWorker
    cluster : distributed.LocalCluster
        The scheduler's cluster (no worker of its own); ``scale`` spawns the replacements.
    note : callable(str)
        Where the replacement is said.
    """
    import threading
    from multiprocessing.connection import wait
    wake_r, wake_w = os.pipe()
    pending = {w.process.sentinel: w for w in workers}

    def watch() -> None:
        while pending:
            ready = wait(list(pending) + [wake_r])
            if wake_r in ready:
                return
            for s in ready:
                w = pending.pop(s)
                # the pipe closes a moment before the child can be reaped: wait for it
                w.process.join()
                note(f"sweep: forked worker pid {w.process.pid} ended (exit code "
                     f"{w.process.exitcode}); a spawned worker takes its place")
                try:
                    cluster.scale(len(cluster.worker_spec) + 1)
                except Exception as exc:  # the cluster is closing: nothing left to run
                    note(f"sweep: no spawned worker in its place: {type(exc).__name__}: "
                         f"{exc}")

    watcher = threading.Thread(target=watch, name="ibev-sweep-worker-watch", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        os.write(wake_w, b"x")
        watcher.join()
        os.close(wake_r)
        os.close(wake_w)


def _forked_worker_main(conn, parent_ends, index: int) -> None:
    """The forked child: wait for the scheduler address, serve as a single-thread worker
    until told to stop (the end of ``conn``) or the scheduler closes, then leave with
    ``os._exit`` (the parent's atexit handlers and finalizers are not this process's).

    Parameters
    ----------
    conn : multiprocessing.connection.Connection
        The read end of this worker's pipe.
    parent_ends : list of Connection
        The write ends this child inherited (its own and the earlier workers'), closed here.
    index : int
        The worker's number (its name ``fork-<index>``).
    """
    code = 1
    try:
        for end in parent_ends:
            end.close()
        try:
            address = conn.recv()
        except EOFError:  # the sweep ended before its scheduler was up
            address = None
        if address is not None:
            _quiet_distributed_logs()
            import asyncio
            asyncio.run(_serve_until_stopped(address, conn, f"fork-{index}"))
        code = 0
    except BaseException:  # noqa: B036 (report whatever it is, then leave)
        import traceback
        traceback.print_exc()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:  # noqa: BLE001 (a closed or captured stream)
                pass
        os._exit(code)


async def _serve_until_stopped(address: str, conn, name: str) -> None:
    """Run a single-thread ``distributed.Worker`` of ``address`` until ``conn`` is readable
    (a message or its end) or the worker closes (the scheduler went away).

    Parameters
    ----------
    address : str
        The scheduler's address.
    conn : multiprocessing.connection.Connection
        The read end of this worker's pipe.
    name : str
        The worker's name on the scheduler.
    """
    import asyncio
    from distributed import Worker
    loop = asyncio.get_running_loop()
    told = asyncio.Event()
    loop.add_reader(conn.fileno(), told.set)
    try:
        async with Worker(address, nthreads=1, name=name, dashboard=False,
                          death_timeout=FORK_START_TIMEOUT_S) as worker:
            ends = [asyncio.ensure_future(worker.finished()), asyncio.ensure_future(told.wait())]
            _, pending = await asyncio.wait(ends, return_when=asyncio.FIRST_COMPLETED)
            for fut in pending:
                fut.cancel()
            if told.is_set():
                # told to leave: a heartbeat still in flight while the worker closes its
                # connections fails, and distributed logs that as an error with a traceback
                _quiet_distributed_logs(logging.CRITICAL + 1)
    finally:
        loop.remove_reader(conn.fileno())


def _quiet_distributed_logs(level: int = logging.ERROR) -> None:
    """Only records of ``level`` and above from ``distributed``'s log handlers (ERROR: as
    ``LocalCluster(silence_logs=logging.ERROR)`` does for its workers)."""
    for handler in logging.getLogger("distributed").handlers:
        if isinstance(handler, logging.StreamHandler):
            handler.setLevel(level)


@contextlib.contextmanager
def _workers_ignore_sigint() -> Iterator[None]:
    """Start worker processes with SIGINT ignored (an ignored signal stays ignored in a
    child): a Ctrl-C reaches the whole foreground group, and only this process should act
    on it, closing the cluster in order instead of every worker dying with a traceback."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _resource_tracker_pid() -> Optional[int]:
    from multiprocessing import resource_tracker
    return getattr(getattr(resource_tracker, "_resource_tracker", None), "_pid", None)


def _stop_resource_tracker() -> None:
    """Stop the helper process that starting worker processes left behind (multiprocessing's
    resource tracker): a sweep leaves no process of its own running when it returns."""
    from multiprocessing import resource_tracker
    stop = getattr(getattr(resource_tracker, "_resource_tracker", None), "_stop", None)
    if stop is not None:
        stop()


# ------------------------------------------------------------------------------------------
# The sweep
# ------------------------------------------------------------------------------------------

def _progress_bar(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    class Bar(tqdm):
        # no monitor thread: local workers are forked after the bar starts, from a process
        # with no thread but the main one (fork_unavailable)
        monitor_interval = 0

    # runs/s always (tqdm's default turns a slow rate into s/run)
    return Bar(total=total, initial=initial, unit="run", file=sys.stderr, smoothing=0.1,
               dynamic_ncols=True, desc="sweep",
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
                          "[{elapsed}<{remaining}, {rate_noinv_fmt}]")


def run_sweep(scenarios: Sequence[Scenario], out_dir, jobs: Optional[int] = None,
              engine: str = "fast", stream: Optional[TextIO] = None, quiet: bool = False,
              scheduler: Optional[str] = None, param_names: Sequence[str] = (),
              batch_s: float = BATCH_S, progress: Optional[bool] = None) -> List[Dict[str, Any]]:
    """Run every scenario not already in ``out_dir``'s journal on Dask; write the outputs.

    Parameters
    ----------
    scenarios : sequence of Scenario
        The grid, in output order (``ibev_energy.offline.sweep_spec``).
    out_dir : path-like
        Created if missing; holds the journal and the outputs (module docstring).
    jobs : int, optional
        Worker processes of the LocalCluster (default: the usable cores); not with
        ``scheduler``.
    engine : {"fast", "reference"}
    stream : text stream, optional
        Where every JSON line is echoed too, in grid order (e.g. stdout).
    quiet : bool
        Nothing on stderr but errors.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler.
    param_names : sequence of str
        Vehicle parameters the sweep varies (one column each).
    batch_s : float
        Target estimated seconds per task (0: one run per task).
    progress : bool, optional
        tqdm bar on stderr; default: when stderr is a terminal and not ``quiet``.

    Returns
    -------
    list of dict
        The rows in grid order (each with ``error``, empty on success), without the nested
        scenario and vehicles of the JSON lines.
    """
    catalogue.accepted("engine", engine, ENGINES)
    if jobs is not None and int(jobs) < 1:
        raise ValueError(f"jobs: {jobs!r}, accepted an integer >= 1")
    if scheduler and jobs is not None:
        raise ValueError("jobs: not accepted with a scheduler (its workers are the cluster's)")
    if not (batch_s >= 0.0 and math.isfinite(batch_s)):
        raise ValueError(f"batch_s: {batch_s!r}, accepted a finite number >= 0")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def note(msg: str) -> None:
        if not quiet:
            if bar is not None:
                bar.write(f"[ibev-sim] {msg}", file=sys.stderr)
            else:
                sys.stderr.write(f"[ibev-sim] {msg}\n")
                sys.stderr.flush()

    bar = None
    with _locked(out):
        code = code_identity()
        cache: dict = {}
        keys = [run_key(sc, engine, code, cache) for sc in scenarios]
        positions: Dict[str, List[int]] = {}
        for i, k in enumerate(keys):
            positions.setdefault(k, []).append(i)
        journal = Journal(out / JOURNAL)
        if journal.cut_bytes:
            note(f"{out / JOURNAL}: cut {journal.cut_bytes} bytes of an unfinished last line "
                 f"(that run is run again)")
        if journal.bad_lines:
            note(f"{out / JOURNAL}: skipped {journal.bad_lines} unreadable line(s)")
        columns = list(CSV_COLUMNS) + list(param_names) + ["grid_index"]
        total = len(scenarios)
        rows: List[Optional[Dict[str, Any]]] = [None] * total
        state = {"next": 0, "done": 0, "resumed": 0}
        outputs = OrderedOutputs(out, columns, stream)

        def deliver(key: str, report: Dict[str, Any]) -> int:
            for i in positions[key]:
                rows[i] = _row(i, scenarios[i], key, report, param_names, cache)
            while state["next"] < total and rows[state["next"]] is not None:
                i = state["next"]
                outputs.write(rows[i])
                # written: keep the flat row only (a sweep of 10^5 runs stays in memory)
                rows[i] = {k: v for k, v in rows[i].items() if k not in _NESTED}
                state["next"] += 1
            state["done"] += len(positions[key])
            return len(positions[key])

        todo: List[Tuple[str, Scenario]] = []
        try:
            for key in positions:
                rec = journal.records.get(key)
                if rec is not None:
                    deliver(key, rec["report"])
                else:
                    todo.append((key, scenarios[positions[key][0]]))
            resumed = state["resumed"] = state["done"]
            if resumed:
                note(f"sweep: {resumed} of {total} runs already in {out / JOURNAL}; "
                     f"{total - resumed} to run")
            show = (not quiet and sys.stderr.isatty()) if progress is None else progress
            bar = _progress_bar(total, resumed, show)
            if todo:
                _execute(todo, engine, code, scheduler, jobs, batch_s, journal, deliver,
                         scenarios, positions, note, bar, t0, state, total)
        finally:
            if bar is not None:
                bar.close()
                bar = None
            outputs.close()
            journal.close()
    failed = sum(1 for r in rows if r is not None and r.get("error"))
    note(f"sweep: {total} runs ({state['resumed']} from the journal), {failed} failed, "
         f"{time.perf_counter() - t0:.1f} s; wrote "
         f"{out}/runs.jsonl, runs.csv and {PARQUET_DIR}/")
    return [r for r in rows if r is not None]


def _execute(todo, engine, code, scheduler, jobs, batch_s, journal, deliver, scenarios,
             positions, note, bar, t0, state, total) -> None:
    """Submit the batches of ``todo`` and take in their results as they finish."""
    from distributed import as_completed
    with connect(scheduler, jobs, note, engine) as (client, threads):
        batches = plan_batches(todo, threads, batch_s, engine)
        note(f"sweep: {len(todo)} runs in {len(batches)} tasks on "
             f"{scheduler or f'a local cluster of {threads} worker(s)'}")
        futures = {client.submit(run_batch, b, engine, code, pure=False): b for b in batches}
        for fut in as_completed(futures):
            batch = futures.pop(fut)
            try:
                res = fut.result()
            except Exception as exc:  # the task is lost (its workers died): not journaled
                msg = f"{type(exc).__name__}: {exc}"
                res = {"worker": "", "rows": [(k, json_safe(error_report(sc, engine, msg)),
                                               False) for k, sc in batch]}
            for key, report, keep in res["rows"]:
                if keep:
                    journal.append({"run_key": key, "report": report, "worker": res["worker"],
                                    "finished_utc": datetime.now(timezone.utc).isoformat(),
                                    "scenario": scenario_record(
                                        scenarios[positions[key][0]])})
                n = deliver(key, report)
                if bar is not None:
                    bar.update(n)
                    if report.get("error"):
                        bar.write(f"[ibev-sim] FAILED {scenarios[positions[key][0]].label()}: "
                                  f"{report['error']}", file=sys.stderr)
                else:
                    sc = scenarios[positions[key][0]]
                    status = ("FAILED " + report["error"] if report.get("error") else
                              f"E4 {report['E4_Wh']:.2f} Wh, {report['wall_s']:.2f} s")
                    note(f"sweep {state['done']}/{total} ({time.perf_counter() - t0:.1f} s): "
                         f"{sc.label()}: {status}")


def scenario_record(sc: Scenario) -> Dict[str, Any]:
    """Every field of a scenario as JSON values (the overrides as a mapping)."""
    d = scenario_dict(sc)
    d["overrides"] = {k: v for k, v in d["overrides"]}
    return json_safe(d)


def _row(index: int, sc: Scenario, key: str, report: Dict[str, Any],
         param_names: Sequence[str], cache: dict) -> Dict[str, Any]:
    """One output row: the report, the run's identity, its varied parameters and, for the
    JSON lines, the full scenario and both resolved vehicles."""
    row = {k: report.get(k) for k in REPORT_KEYS}
    row.update(sweep_columns(report.get("drive_quality")))
    row["error"] = report.get("error") or ""
    row.update(run_key=key, vehicle=sc.vehicle, design=sc.design)
    given = dict(sc.overrides)
    for name in param_names:
        row[name] = given.get(name)
    row["grid_index"] = index
    params_design, params_plant = vehicle_params(sc)
    row["scenario"] = scenario_record(sc)
    row["vehicle_design"] = plain_params(params_design, cache)
    row["vehicle_plant"] = plain_params(params_plant, cache)
    return row
