"""Child processes that cannot outlive the one that started them.

Tests, benchmarks and tools that start processes (``run_cycle.sh``, node console scripts,
benchmark children) use :class:`Child` instead of bare ``subprocess``:

* each child leads its own process group (``start_new_session``), so one ``killpg``
  reaches everything it started in turn (``run_cycle.sh``'s nodes, a benchmark's stand-ins);
* output goes to files, never pipes: a grandchild that still holds a pipe cannot make the
  reader wait for an end of file that never comes (``subprocess.run(capture_output=True,
  timeout=...)`` kills the child, then reads its pipes without a deadline);
* a wait has a deadline; when it passes the whole group is terminated, then killed, and
  :class:`ChildTimeout` says which command, after how long, with the tail of its log;
* :func:`started` lists every child since :func:`forget` was called, so a test harness can
  print each one's exit status and log tail when a test fails.

No rclpy import: the module runs anywhere.
"""

from __future__ import annotations

import fcntl
import itertools
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Sequence

#: How long a terminated group gets to exit before it is killed (s).
TERM_GRACE_S = 10.0
#: Lines of each log shown by :meth:`Child.describe`.
TAIL_LINES = 40

_started: List["Child"] = []


class ChildTimeout(AssertionError):
    """A child did not end within its deadline; its group has been killed.

    An ``AssertionError`` so that pytest reports it as the test's failure, with the message.
    """


#: Runs argv[1:] with SIGTERM as its parent-death signal (Linux prctl PR_SET_PDEATHSIG,
#: which survives the exec); used where util-linux's ``setpriv`` is missing.
_PDEATHSIG_EXEC = ("import ctypes, os, signal, sys; "
                   "ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0); "
                   "os.execvp(sys.argv[1], sys.argv[1:])")


def _with_parent_death_signal(cmd: List[str]) -> List[str]:
    """``cmd`` wrapped so that it gets SIGTERM when its parent dies.

    A wrapper, not ``preexec_fn``: a fork of a process with threads (rclpy's) may deadlock
    running Python code before the exec.
    """
    setpriv = shutil.which("setpriv")
    if setpriv:
        return [setpriv, "--pdeathsig", "TERM", "--", *cmd]
    return [sys.executable, "-c", _PDEATHSIG_EXEC, *cmd]


def tail(path: Path, lines: int = TAIL_LINES) -> str:
    """The last ``lines`` lines of a text file ('' if it does not exist)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 64 * 1024))
            text = f.read().decode("utf-8", errors="replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


class Child:
    """One child process in a process group of its own (or of its parent's), logged to files.

    Parameters
    ----------
    cmd
        The command (argv list).
    env, cwd
        As for ``subprocess.Popen``.
    log_dir
        Folder for ``<name>.out`` / ``<name>.err`` (a temporary folder when ``None``).
    name
        Short name used in log file names and messages (default: the command's basename).
    own_group
        True (default): the child leads a new session and process group, and
        :meth:`stop` kills that whole group. False: the child stays in its parent's group
        (a benchmark's stand-ins, so that a ``killpg`` of the benchmark reaches them too)
        and gets SIGTERM when its parent dies.
    merge_stderr
        Write stderr into the ``.out`` file too.
    extra_logs
        Further files (``run.log`` of a run directory...) whose tails :meth:`describe` shows.
    """

    def __init__(self, cmd: Sequence[str], *, env: Optional[Mapping[str, str]] = None,
                 cwd: Optional[os.PathLike] = None, log_dir: Optional[os.PathLike] = None,
                 name: Optional[str] = None, own_group: bool = True, merge_stderr: bool = False,
                 extra_logs: Iterable[os.PathLike] = (), stdin_text: Optional[str] = None):
        self.cmd = [str(c) for c in cmd]
        self.name = name or Path(self.cmd[0]).name
        if log_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="ibev-child-")
            log_dir = self._tmp.name
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        base = self.log_dir / self.name.replace("/", "_")
        self.out_path = Path(f"{base}.out")
        self.err_path = self.out_path if merge_stderr else Path(f"{base}.err")
        self.extra_logs = [Path(p) for p in extra_logs]
        self.own_group = own_group
        self.t_start = time.monotonic()
        self.t_end: Optional[float] = None
        stdin = subprocess.DEVNULL
        if stdin_text is not None:
            stdin_file = tempfile.TemporaryFile()
            stdin_file.write(stdin_text.encode())
            stdin_file.seek(0)
            stdin = stdin_file
        with open(self.out_path, "wb") as out:
            err = subprocess.STDOUT if merge_stderr else open(self.err_path, "wb")
            try:
                argv = self.cmd if own_group else _with_parent_death_signal(self.cmd)
                self.proc = subprocess.Popen(
                    argv, env=None if env is None else dict(env), cwd=cwd, stdin=stdin,
                    stdout=out, stderr=err, start_new_session=own_group)
            finally:
                if err is not subprocess.STDOUT:
                    err.close()
                if stdin is not subprocess.DEVNULL:
                    stdin.close()
        self.pid = self.proc.pid
        _started.append(self)

    # -- state ------------------------------------------------------------------------
    @property
    def returncode(self) -> Optional[int]:
        return self.proc.poll()

    def running(self) -> bool:
        return self.proc.poll() is None

    def group_members(self) -> List[int]:
        """Pids still in this child's process group (its own, when ``own_group``)."""
        if not self.own_group:
            return [self.pid] if self.running() else []
        return group_members(self.pid)

    @property
    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace") if self.out_path.exists() else ""

    @property
    def stderr(self) -> str:
        if self.err_path == self.out_path:
            return ""
        return self.err_path.read_text(errors="replace") if self.err_path.exists() else ""

    # -- waiting and stopping ---------------------------------------------------------
    def wait(self, timeout_s: float) -> int:
        """Exit status within ``timeout_s``; else stop the group and raise ChildTimeout.

        Whatever the child left running in its group when it ended is stopped too.
        """
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.stop()
            raise ChildTimeout(f"{self.name} did not end within {timeout_s:g} s; its process "
                               f"group was stopped\n{self.describe()}") from None
        self.t_end = time.monotonic()
        if self.own_group and self.group_members():
            self.stop()
        return rc

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the child alone (not its group)."""
        if self.running():
            self.proc.send_signal(sig)

    def stop(self, grace_s: float = TERM_GRACE_S) -> Optional[int]:
        """SIGTERM to the group, SIGKILL to what is left after ``grace_s``; reap the child.

        Returns the child's exit status. Safe to call more than once.
        """
        self._signal_group(signal.SIGTERM)
        t_end = time.monotonic() + grace_s
        while time.monotonic() < t_end and (self.running() or self.group_members()):
            time.sleep(0.05)
        self._signal_group(signal.SIGKILL)
        try:
            self.proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            pass
        # SIGKILL is sent at once, but a killed process takes a while to exit on a busy
        # machine: return once the group has no live member (bounded), not before
        t_end = time.monotonic() + grace_s
        while self.own_group and self.group_members() and time.monotonic() < t_end:
            time.sleep(0.02)
        if self.t_end is None:
            self.t_end = time.monotonic()
        return self.proc.poll()

    def _signal_group(self, sig: int) -> None:
        if self.own_group:
            try:
                os.killpg(self.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
        elif self.running():
            self.proc.send_signal(sig)

    # -- diagnosis --------------------------------------------------------------------
    def describe(self, lines: int = TAIL_LINES) -> str:
        """Command, exit status, run time and the tail of every log of this child."""
        rc = self.proc.poll()
        status = "still running" if rc is None else f"exit status {rc}"
        took = (self.t_end or time.monotonic()) - self.t_start
        parts = [f"--- {self.name}: {status} after {took:.1f} s: {' '.join(self.cmd)}"]
        logs = [self.out_path] + ([] if self.err_path == self.out_path else [self.err_path])
        for path in logs + self.extra_logs:
            text = tail(path, lines)
            if text:
                parts.append(f"--- tail of {path}:\n{text}")
        return "\n".join(parts)

    def __enter__(self) -> "Child":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def run(cmd: Sequence[str], timeout_s: float, **kw) -> Child:
    """Run ``cmd`` to its end within ``timeout_s`` (ChildTimeout otherwise).

    The returned :class:`Child` has ``returncode``, ``stdout`` and ``stderr`` like
    ``subprocess.CompletedProcess`` (text, read from its log files).
    """
    child = Child(cmd, **kw)
    child.wait(timeout_s)
    return child


def group_members(pgid: int) -> List[int]:
    """Pids of live processes in process group ``pgid`` (zombies excluded)."""
    out = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry.name}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z" and int(fields[2]) == pgid:
            out.append(int(entry.name))
    return out


def processes_with_env(key: str, value: str, exclude: Iterable[int] = ()) -> Dict[int, str]:
    """{pid: command line} of live processes whose environment holds ``key=value``."""
    want = f"{key}={value}".encode()
    skip = set(exclude) | {os.getpid()}
    out = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit() or int(entry.name) in skip:
            continue
        try:
            if want not in Path(f"/proc/{entry.name}/environ").read_bytes().split(b"\0"):
                continue
            stat = Path(f"/proc/{entry.name}/stat").read_text()
            if stat[stat.rindex(")") + 2] == "Z":
                continue
            cmdline = Path(f"/proc/{entry.name}/cmdline").read_bytes()
        except OSError:
            continue
        out[int(entry.name)] = cmdline.replace(b"\0", b" ").decode(errors="replace").strip()
    return out


#: Domain ids for tests (run_cycle.sh picks its own from 200..232 under the same locks).
TEST_DOMAINS = range(1, 200)
_domain_cursor = itertools.count(random.randrange(len(TEST_DOMAINS)))


def hold_ros_domain(domains: range = TEST_DOMAINS):
    """(domain id, open lock file) of a ROS domain no other holder on this machine has.

    The lock is ``/tmp/ibev-domain-<id>.lock`` (``flock``, the scheme ``run_cycle.sh``
    uses); it is held until the file is closed. Ids are tried round robin, so consecutive
    callers in one process never get the same one.
    """
    for _ in range(len(domains)):
        domain = domains[next(_domain_cursor) % len(domains)]
        lock = open(f"/tmp/ibev-domain-{domain}.lock", "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        return domain, lock
    raise RuntimeError(f"no free ROS domain id in {domains.start}..{domains.stop - 1}: "
                       "all are locked (/tmp/ibev-domain-<id>.lock)")


def started() -> List[Child]:
    """Every child started since the last :func:`forget`."""
    return list(_started)


def forget() -> None:
    """Start a new list for :func:`started` (a harness calls this before each test)."""
    _started.clear()
