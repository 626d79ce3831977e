"""The plant's flow control and command watchdog as pure bookkeeping (no ROS): each rule
and its counter-example on constructed times."""

import pytest

from ibev_plant.flow_control import FlowControl
from ibev_plant.watchdog import CommandWatchdog


def test_flow_control_off_never_blocks():
    f = FlowControl(window_steps=0, timeout_s=1.0)
    assert not f.on and not f.blocks(10_000)


@pytest.mark.parametrize("window", [1, 3, 10])
def test_a_step_blocks_only_beyond_the_window(window):
    f = FlowControl(window_steps=window, timeout_s=1.0)
    assert not f.blocks(window - 1)  # no ack yet (acked -1): steps 0..W-1 go
    assert f.blocks(window)
    f.ack(4, now_s=0.0)
    assert not f.blocks(4 + window) and f.blocks(4 + window + 1)


def test_an_ack_releases_the_held_step_and_the_wait_is_counted():
    f = FlowControl(window_steps=2, timeout_s=1.0)
    f.hold(2, now_s=10.0)  # 2 - (-1) > 2
    assert not f.ack(-1, now_s=10.1)  # not newer: ignored
    assert f.ack(0, now_s=10.5)  # 2 - 0 <= 2: may go
    assert f.release(now_s=10.5) == 2 and f.held_k is None
    assert f.holds == 1 and f.wait_s == pytest.approx(0.5) and f.wait_max_s == pytest.approx(0.5)
    assert "1 step(s) held" in f.summary() and "on to the end" in f.summary()


def test_an_ack_too_old_keeps_the_hold():
    f = FlowControl(window_steps=1, timeout_s=1.0)
    f.hold(5, now_s=0.0)
    assert not f.ack(2, now_s=0.1)  # 5 - 2 > 1: still blocked
    assert f.held_k == 5


def test_a_stall_is_reported_only_past_the_timeout_since_the_last_progress():
    f = FlowControl(window_steps=1, timeout_s=1.0)
    assert f.stalled_s(100.0) is None  # nothing held
    f.hold(5, now_s=0.0)
    assert f.stalled_s(0.9) is None
    f.ack(2, now_s=0.8)  # progress, but not enough to release
    assert f.stalled_s(1.5) is None  # 0.7 s since the progress
    assert f.stalled_s(1.9) == pytest.approx(1.1)
    f.dropped = "gone"
    assert f.stalled_s(5.0) is None and not f.blocks(100)
    assert "dropped (gone)" in f.summary()


def test_the_watchdog_is_not_armed_before_the_first_command():
    w = CommandWatchdog(timeout_s=0.5)
    assert w.overdue_s(1e6) is None
    w.restart(10.0)
    assert w.last_valid_s is None


def test_the_watchdog_trips_past_the_timeout_and_recovers_on_a_valid_command():
    w = CommandWatchdog(timeout_s=0.5)
    assert w.feed(1.0) is None
    assert w.overdue_s(1.5) is None  # exactly the timeout: not yet
    assert w.overdue_s(1.6) == pytest.approx(0.6)
    w.trip()
    assert w.tripped and w.trips == 1 and w.overdue_s(9.0) is None  # trips once
    assert w.feed(2.0) == pytest.approx(1.0)  # back under control after 1 s
    assert not w.tripped and w.overdue_s(2.4) is None


def test_a_sim_fault_is_not_undone_by_a_late_command():
    w = CommandWatchdog(timeout_s=0.5)
    w.feed(0.0)
    w.trip()
    w.fault = "watchdog: ..."
    assert w.feed(3.0) is None and w.tripped


def test_a_hold_for_a_reader_restarts_the_count():
    w = CommandWatchdog(timeout_s=0.5)
    w.feed(0.0)
    w.restart(2.0)  # the plant held a step for the monitor until t = 2 s
    assert w.overdue_s(2.4) is None and w.overdue_s(2.6) == pytest.approx(0.6)
