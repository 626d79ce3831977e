"""Ending a node process: destroy nodes and executor, bounded in time by a native timer."""

from __future__ import annotations

import contextlib
import ctypes
import faulthandler
import os
import sys
from typing import Callable, Optional, Sequence

import rclpy
from rclpy.node import Node


#: Seconds a node process's rclpy teardown may take before the process ends without it.
TEARDOWN_TIMEOUT_S = 15.0


class _SigEvent(ctypes.Structure):
    """glibc's ``struct sigevent`` on 64-bit Linux (64 bytes)."""
    _fields_ = [("sigev_value", ctypes.c_long), ("sigev_signo", ctypes.c_int),
                ("sigev_notify", ctypes.c_int), ("function", ctypes.c_void_p),
                ("attribute", ctypes.c_void_p), ("_pad", ctypes.c_char * 32)]


class _ITimerSpec(ctypes.Structure):
    _fields_ = [("interval_s", ctypes.c_long), ("interval_ns", ctypes.c_long),
                ("value_s", ctypes.c_long), ("value_ns", ctypes.c_long)]


def _exit_timer(status: int, timeout_s: float) -> Optional[Callable[[], None]]:
    """Arm a one-shot POSIX timer that calls ``_exit(status)`` in a thread of its own.

    Native (``timer_create`` with ``SIGEV_THREAD``): it fires even while the main thread
    is stuck in C++ holding the GIL, where no Python watchdog could run. Returns the
    function that disarms it, or None where the timer cannot be armed (then the teardown
    is simply unbounded, as before).
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if ctypes.sizeof(_SigEvent) != 64 or ctypes.sizeof(ctypes.c_void_p) != 8:
            return None
        sev = _SigEvent(int(status), 0, 2,  # SIGEV_THREAD
                        ctypes.cast(libc._exit, ctypes.c_void_p).value, None)
        timer = ctypes.c_void_p()
        if libc.timer_create(1, ctypes.byref(sev), ctypes.byref(timer)) != 0:  # MONOTONIC
            return None
        whole = int(timeout_s)
        spec = _ITimerSpec(0, 0, whole, int((timeout_s - whole) * 1e9))
        if libc.timer_settime(timer, 0, ctypes.byref(spec), None) != 0:
            libc.timer_delete(timer)
            return None
    except (AttributeError, OSError, TypeError):
        return None
    return lambda: libc.timer_delete(timer)


def _bounded_teardown(nodes: Sequence[Node], executor, status: int,
                      exit_process: bool = False) -> None:
    """:func:`_teardown`, ended with ``_exit(status)`` after :data:`TEARDOWN_TIMEOUT_S`
    (with the threads' tracebacks on stderr a second before, to say where it hung).

    With ``exit_process`` the process ends here with ``_exit(status)`` after the teardown
    as well: the EventsExecutor's C++ destructor, which would run when the executor is
    released, aborts the process ("Destroying callback manager with callbacks remaining",
    SIGABRT) when a signal cut the start-up short; nothing is left that the OS does not
    release. For callers with nothing to do after :func:`run_nodes` (the node mains).
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()  # _exit does not flush
    disarm = _exit_timer(status, TEARDOWN_TIMEOUT_S)
    if disarm is not None:
        faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT_S - 1.0, exit=False)
    try:
        _teardown(nodes, executor)
    finally:
        if disarm is not None:
            disarm()
            faulthandler.cancel_dump_traceback_later()
    if exit_process:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(status)


def _teardown(nodes: Sequence[Node], executor) -> None:
    """Destroy nodes and executor and shut rclpy down, tolerating a dead context."""
    if executor is not None:
        try:
            executor.shutdown()
        except (Exception, KeyboardInterrupt):  # noqa: BLE001 - context may already be gone
            pass
    for n in nodes:
        try:
            n.destroy_node()
        except (Exception, KeyboardInterrupt):  # noqa: BLE001
            pass
    rclpy.try_shutdown()
