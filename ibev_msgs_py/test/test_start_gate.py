"""The start gate: inputs before ``plant/start`` are held in order, handed on at the start,
bounded, and nothing is held after it."""

import pytest

from ibev_msgs_py.start_gate import StartGate


def test_messages_before_the_start_are_held_and_replayed_in_order():
    gate = StartGate()
    got = []
    a = gate.wrap(lambda m: got.append(("a", m)))
    b = gate.wrap(lambda m: got.append(("b", m)))
    a(1)
    b(2)
    a(3)
    assert got == [] and gate.held == 3
    assert gate.open(1_000) == 3
    assert got == [("a", 1), ("b", 2), ("a", 3)]
    assert gate.held == 0 and gate.replayed == 3 and gate.start_ns == 1_000
    a(4)  # after the start: at once
    assert got[-1] == ("a", 4) and gate.held == 0


def test_without_a_gate_the_early_messages_would_be_taken_before_the_origin():
    # counter-example: a plain callback takes the first message before t_0 is known
    seen_origin = []
    origin = {"t0": None}
    plain = (lambda m: seen_origin.append(origin["t0"]))
    plain(1)
    assert seen_origin == [None]
    gate = StartGate()
    gated = gate.wrap(lambda m: seen_origin.append(gate.start_ns))
    gated(1)
    gate.open(5)
    assert seen_origin == [None, 5]


def test_the_hold_is_bounded_and_counts_what_it_dropped():
    gate = StartGate(max_held=2)
    got = []
    cb = gate.wrap(got.append)
    for m in range(5):
        cb(m)
    assert gate.held == 2 and gate.dropped == 3
    gate.open(0)
    assert got == [3, 4]


def test_waiting_time_runs_from_the_first_held_message():
    now = [10.0]
    gate = StartGate(now_s=lambda: now[0])
    assert gate.waiting_s() == 0.0
    cb = gate.wrap(lambda m: None)
    cb("x")
    now[0] = 12.5
    assert gate.waiting_s() == pytest.approx(2.5)
    gate.open(0)
    assert gate.waiting_s() == 0.0


def test_the_start_is_taken_once_and_the_bound_is_validated():
    gate = StartGate()
    gate.open(7)
    with pytest.raises(RuntimeError, match="open already"):
        gate.open(8)
    with pytest.raises(ValueError, match=r"max_held: 0, accepted an integer >= 1"):
        StartGate(max_held=0)
