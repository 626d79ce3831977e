"""Shared fixtures of the cross-package tests: ROS domains, contexts, waits and script runs.

* ``ros_domain``: a ROS_DOMAIN_ID no other test, pytest run or ``run_cycle.sh`` on this
  machine uses at the same time (a lock file per id, the scheme ``run_cycle.sh`` uses for
  its own ids 200..232), taken round robin so that consecutive tests never share one.
* ``ros_env``: a callable giving the environment of a child process on that domain
  (LOCALHOST discovery, Agg plots) with extra variables.
* ``ros_context``: an initialised rclpy context on that domain, shut down afterwards.
* ``spin_until``: spin an executor until a condition holds, failing with what was awaited
  after a deadline (a condition with a deadline, never a sleep).
* ``run_script``: ``scripts/run_cycle.sh`` (or any command) to its end in a process group
  of its own, logs in files, the group killed on timeout; failures show the logs' tails.
"""

import itertools
import os
import sys
import time
from pathlib import Path

import pytest

from ibev_msgs_py import procs

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "run_cycle.sh"
BIN = Path(sys.executable).parent
#: Deadlines sized for a machine five times slower than the one the suite was timed on
#: (a flat run_cycle.sh takes 10-30 s there).
RUN_TIMEOUT_S = 600.0


@pytest.fixture
def ros_domain():
    domain, lock = procs.hold_ros_domain()
    yield domain
    lock.close()


@pytest.fixture
def ros_env(ros_domain):
    def make(**extra):
        env = dict(os.environ, ROS_DOMAIN_ID=str(ros_domain),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", MPLBACKEND="Agg")
        env.update({k: str(v) for k, v in extra.items()})
        return env
    return make


@pytest.fixture
def ros_context(ros_domain):
    rclpy = pytest.importorskip("rclpy")
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def ros_nodes(ros_context):
    """``(context, made)``: append the nodes a test builds to ``made``; they are destroyed
    at the end, before the context shuts down."""
    made = []
    yield ros_context, made
    for n in made:
        n.destroy_node()


def wait_until(executor, cond, what, timeout_s=120.0, each=None):
    """Spin ``executor`` until ``cond()`` holds; AssertionError naming ``what`` after
    ``timeout_s``. ``each`` (optional) runs before every spin (a publisher's next message)."""
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, f"timeout after {timeout_s:g} s waiting for {what}"
        if each is not None:
            each()
        executor.spin_once(timeout_sec=0.01)


@pytest.fixture
def spin_until():
    return wait_until


class ScriptRun:
    """A finished (or timed-out) command: ``returncode``, ``stdout``, ``stderr``, ``out``
    (the run directory when ``--out`` was given) and ``describe()`` for messages."""

    def __init__(self, child, out):
        self.child, self.out = child, out
        self.returncode = child.returncode
        self.stdout, self.stderr = child.stdout, child.stderr

    def describe(self):
        return self.child.describe()


@pytest.fixture
def run_script(ros_env, tmp_path):
    """``run_script(args, timeout_s=..., env=..., script=...)``: run ``run_cycle.sh args``."""
    runs = itertools.count()

    def run(args, timeout_s=RUN_TIMEOUT_S, env=None, script=SCRIPT, **extra_env):
        args = [str(a) for a in args]
        out = Path(args[args.index("--out") + 1]) if "--out" in args else None
        child = procs.Child(["bash", str(script), *args], env=env or ros_env(**extra_env),
                            log_dir=tmp_path / f"script-{next(runs)}", name="run_cycle",
                            extra_logs=[out / "run.log"] if out else [])
        child.wait(timeout_s)
        return ScriptRun(child, out)

    return run


@pytest.fixture
def heavy_vehicle(tmp_path):
    """A copy of the lithium-ion vehicle file with the mass 900 kg instead of 700 kg (its
    plausible range widened to hold it: a value outside its own range is refused)."""
    from ibev_plant.params import DATA_DIR
    text = (DATA_DIR / "molina_itb3_liion.yaml").read_text()
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("m_v_kg: {value: 700.0"))
    assert "range: [600.0, 850.0]" in line
    heavy = tmp_path / "heavy.yaml"
    heavy.write_text(text.replace(line, line.replace("value: 700.0", "value: 900.0")
                                  .replace("range: [600.0, 850.0]", "range: [600.0, 1000.0]")))
    return heavy


@pytest.fixture(scope="session")
def imk1_linear_model(tmp_path_factory):
    """IMK-1 linearized on the default vehicle, as ``ibev-linearize --json`` writes it (the
    design file estimator and controller read). Read-only: copy it to change it."""
    import json

    from ibev_plant.linearize import linearize
    path = tmp_path_factory.mktemp("imk1_linear_model") / "linear_model.json"
    path.write_text(json.dumps(linearize("IMK-1").to_dict()))
    return path


@pytest.fixture(scope="session")
def sweep_checks():
    """``tests/sweep_checks.py``: a sweep's rows against the same runs made serially."""
    import importlib.util
    path = Path(__file__).resolve().parent / "sweep_checks.py"
    spec = importlib.util.spec_from_file_location("ibev_tests_sweep_checks", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
