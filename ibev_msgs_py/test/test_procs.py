"""ibev_msgs_py.procs: process groups that go with their leader, logs, survivors, domains."""

import fcntl
import os
import sys
import time
import uuid

import pytest

from ibev_msgs_py import procs


def _gone(pids, timeout_s=30.0):
    """True once none of ``pids`` is alive (zombies count as gone)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not [p for p in pids if _alive(p)]:
            return True
        time.sleep(0.05)
    return False


def _alive(pid):
    try:
        stat = open(f"/proc/{pid}/stat").read()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def test_run_gives_status_and_output_like_completed_process():
    res = procs.run([sys.executable, "-c",
                     "import sys; print('out'); print('err', file=sys.stderr); sys.exit(3)"],
                    60.0)
    assert (res.returncode, res.stdout, res.stderr) == (3, "out\n", "err\n")
    text = res.describe()
    assert "exit status 3" in text and "out" in text and "err" in text


def test_a_grandchild_holding_the_output_does_not_hold_the_caller():
    """``bash`` leaves a background sleep with its stdout open: ``run`` returns when bash
    ends and the sleep goes with the group (a pipe reader would wait for it)."""
    t0 = time.monotonic()
    res = procs.run(["bash", "-c", "sleep 1000 & echo $!"], 60.0)
    assert time.monotonic() - t0 < 60.0
    sleeper = int(res.stdout.split()[0])
    assert _gone([sleeper])


def test_timeout_stops_the_whole_group_and_says_so(tmp_path):
    child = procs.Child(["bash", "-c", "sleep 1000 & echo $!; echo started; wait"],
                        log_dir=tmp_path, name="sleeper")
    t_end = time.monotonic() + 60.0
    while "started" not in child.stdout:
        assert time.monotonic() < t_end
        time.sleep(0.02)
    sleeper = int(child.stdout.split()[0])
    with pytest.raises(procs.ChildTimeout, match=r"sleeper did not end within 0.5 s") as err:
        child.wait(0.5)
    assert "tail of" in str(err.value) and "started" in str(err.value)
    assert _gone([child.pid, sleeper])
    assert child.group_members() == []


def test_stop_kills_what_ignores_sigterm(tmp_path):
    code = ("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print('ready', flush=True); time.sleep(1000)")
    child = procs.Child([sys.executable, "-c", code], log_dir=tmp_path)
    t_end = time.monotonic() + 60.0
    while "ready" not in child.stdout:
        assert time.monotonic() < t_end
        time.sleep(0.02)
    t0 = time.monotonic()
    rc = child.stop(grace_s=0.5)
    assert rc == -9 and time.monotonic() - t0 < 30.0


@pytest.mark.parametrize("setpriv", [True, False])
def test_a_child_in_its_parents_group_dies_with_the_parent(tmp_path, setpriv):
    """own_group=False: the parent's group holds it, and the kernel sends SIGTERM when the
    parent dies even without a group kill (the parent ends with os._exit here); through
    util-linux's setpriv, or the Python wrapper where setpriv is not on PATH."""
    marker = uuid.uuid4().hex
    path = os.environ["PATH"] if setpriv else os.path.dirname(sys.executable)
    parent = ("import os, sys, time\n"
              "from ibev_msgs_py import procs\n"
              "c = procs.Child([sys.executable, '-c', 'import time; time.sleep(1000)'],\n"
              "                own_group=False)\n"
              "print(c.pid, flush=True)\n"
              "time.sleep(0.5)\n"
              "os._exit(0)\n")
    res = procs.run([sys.executable, "-c", parent], 60.0,
                    env=dict(os.environ, MARK=marker, PATH=path))
    assert res.returncode == 0, res.describe()
    assert _gone([int(res.stdout.split()[0])])
    assert procs.processes_with_env("MARK", marker) == {}


def test_processes_with_env_finds_a_marked_process(tmp_path):
    marker = uuid.uuid4().hex
    with procs.Child([sys.executable, "-c", "import time; time.sleep(1000)"],
                     env=dict(os.environ, MARK=marker), log_dir=tmp_path) as child:
        t_end = time.monotonic() + 60.0
        while child.pid not in procs.processes_with_env("MARK", marker):
            assert time.monotonic() < t_end
            time.sleep(0.02)
    assert procs.processes_with_env("MARK", marker) == {}  # stopped on leaving the block


def test_started_lists_the_children_since_forget(tmp_path):
    procs.forget()
    a = procs.run(["true"], 60.0)
    b = procs.run(["false"], 60.0)
    assert procs.started() == [a, b] and b.returncode == 1
    procs.forget()
    assert procs.started() == []


def test_held_domains_are_distinct_and_locked():
    (a, lock_a), (b, lock_b) = procs.hold_ros_domain(), procs.hold_ros_domain()
    try:
        assert a != b and 1 <= a < 200 and 1 <= b < 200
        with open(f"/tmp/ibev-domain-{a}.lock", "w") as other:
            with pytest.raises(OSError):
                fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        lock_a.close()
        lock_b.close()


def test_no_free_domain_is_an_error_naming_the_range():
    held = []
    try:
        with pytest.raises(RuntimeError, match=r"no free ROS domain id in 240..241"):
            for _ in range(3):
                held.append(procs.hold_ros_domain(range(240, 242)))
        assert len(held) == 2
    finally:
        for _, lock in held:
            lock.close()
