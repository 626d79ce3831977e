"""Suite-wide guards for every package's tests.

* Every process a test starts inherits ``IBEV_TEST_SESSION`` (a token of this pytest run,
  of each worker in a parallel run: ``scripts/test.sh`` runs the suite on pytest-xdist).
  After each test, any live process still carrying the token is a survivor: the test gets
  a teardown error naming it, and the survivor is killed so the next test starts clean.
* The run holds a ROS domain of its own (``ROS_DOMAIN_ID`` of this process, locked as
  ``run_cycle.sh`` locks its ids), so nothing a test starts uses domain 0 or meets another
  pytest run or ``run_cycle.sh`` on this machine.
* SIGINT is not inherited as ignored (a run started in the background), so the tests
  that interrupt ``run_cycle.sh`` with SIGINT test what a user's Ctrl-C does.
* When a test fails, the exit status and log tail of every child it started through
  :mod:`ibev_msgs_py.procs` is added to its report.
* Temporary files of this run and of everything it starts go below pytest's own base
  directory (``TMPDIR``), which pytest rotates: a child killed on purpose (the survivor
  tests SIGKILL benchmarks) cannot leave its temporary directory in the machine's /tmp.
"""

import os
import signal
import tempfile
import time
import uuid
from pathlib import Path

import pytest

from ibev_msgs_py import procs

SESSION_KEY = "IBEV_TEST_SESSION"
#: How long a test's children get to finish their own teardown before they count as
#: survivors (a node process bounds its DDS teardown to 15 s).
SURVIVOR_GRACE_S = 30.0


_session_domain = []


def pytest_configure(config):
    os.environ.setdefault(SESSION_KEY, uuid.uuid4().hex)
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker:  # a worker of a parallel run: its own token, or it would kill its sibling's
        os.environ[SESSION_KEY] = f"{os.environ[SESSION_KEY]}-{worker}"
    # Started as a background job of a non-interactive shell (nohup, `&`), this process
    # ignores SIGINT, and an ignored signal stays ignored in every child: run_cycle.sh could
    # not trap the SIGINT a test sends it. Children get the default disposition instead.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    # whatever a test starts without naming a domain gets this run's own, never 0
    domain, lock = procs.hold_ros_domain()
    _session_domain.append(lock)
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.hookimpl(specname="pytest_configure", trylast=True)  # after the tmp_path plugin
def _temporary_files_below_basetemp(config):
    tmp = config._tmp_path_factory.getbasetemp() / "tmp"
    tmp.mkdir(exist_ok=True)
    os.environ["TMPDIR"] = str(tmp)
    tempfile.tempdir = str(tmp)


def _survivors():
    return procs.processes_with_env(SESSION_KEY, os.environ[SESSION_KEY])


@pytest.fixture(autouse=True)
def no_survivors():
    """Fail a test that leaves a process of its own running (and kill that process)."""
    procs.forget()
    yield
    left = _survivors()
    t_end = time.monotonic() + SURVIVOR_GRACE_S
    while left and time.monotonic() < t_end:
        time.sleep(0.1)
        left = _survivors()
    if not left:
        return
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    pytest.fail(f"{len(left)} process(es) outlived the test by {SURVIVOR_GRACE_S:g} s "
                f"(killed now): " + "; ".join(f"{pid}: {cmd}" for pid, cmd in left.items()),
                pytrace=False)


#: Tests (node ids) and whole modules measured to take a second or more (scripts/slow_tests.py).
SLOW_TESTS = Path(__file__).resolve().parent / "tests" / "slow_tests.txt"


def pytest_collection_modifyitems(config, items):
    """Mark the measured slow tests ``slow`` (``scripts/test.sh --quick`` leaves them out);
    ``IBEV_SLOW_LIST=off`` leaves them unmarked (to measure them again)."""
    if os.environ.get("IBEV_SLOW_LIST") == "off":
        return
    try:
        lines = SLOW_TESTS.read_text().splitlines()
    except FileNotFoundError:
        return
    listed = {ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")}
    for item in items:
        if item.nodeid in listed or item.nodeid.split("::")[0] in listed:
            item.add_marker(pytest.mark.slow)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.failed and report.when in ("call", "teardown"):
        children = procs.started()
        if children:
            report.sections.append(("children started by this test",
                                    "\n".join(c.describe() for c in children)))
