"""The latency recorder on analytic cases; each check is also shown failing on a
constructed counter-example (so that none of them passes vacuously)."""

import math
import tracemalloc

import pytest

from ibev_plant.latency import (LATENCY_PREFIX, LatencyRecorder, LogHistogram, format_line,
                                parse_lines)

MS = 1_000_000
US = 1_000
DT = 10 * MS  # 100 Hz
RATIO = 10.0 ** (1.0 / 100)  # one bin at the default resolution


def _bound_ok(reported_ns, exact_ns):
    """A quantile bound: not below the exact value, at most one bin (plus 1 ns) above."""
    return exact_ns <= reported_ns <= exact_ns * RATIO + 1


def _run(latencies_ns, lateness_ns=None, origin_ns=0):
    """Samples on the grid (or ``lateness_ns[k]`` late), command k ``latencies_ns[k]``
    after its sample (None: never); ends when sample n would be due."""
    rec = LatencyRecorder(DT, origin_ns=origin_ns)
    events = []
    for k, lat in enumerate(latencies_ns):
        t_pub = origin_ns + k * DT + (0 if lateness_ns is None else lateness_ns[k])
        events.append((t_pub, 0, k))
        if lat is not None:
            events.append((t_pub + lat, 1, k))
    for t, kind, k in sorted(events):
        if kind == 0:
            rec.sample_published(k, t)
        else:
            rec.command_taken(k, t)
    rec.finish(origin_ns + len(latencies_ns) * DT)
    return rec.summary()


def test_histogram_quantiles_bound_the_exact_order_statistics():
    h = LogHistogram()
    values = [i * US for i in range(1, 10001)]  # 1 us .. 10 ms, uniform
    for v in reversed(values):
        h.add(v)
    # nearest rank: p50 is the 5000th smallest, p99 the 9900th
    assert _bound_ok(h.quantile_ns(0.5), 5000 * US)
    assert _bound_ok(h.quantile_ns(0.99), 9900 * US)
    assert h.quantile_ns(1.0) == h.max_ns == 10000 * US
    assert h.count == 10000
    # counter-example: the exact value of another rank is outside the bound
    assert not _bound_ok(h.quantile_ns(0.5), 4800 * US)
    assert not _bound_ok(h.quantile_ns(0.5), 5200 * US)


def test_histogram_below_the_lowest_edge_and_above_the_highest():
    h = LogHistogram(lo_ns=1_000, hi_ns=10_000, bins_per_decade=10)
    h.add(0)
    assert h.quantile_ns(0.5) == 0  # capped at the exact max
    h.add(500)
    assert h.quantile_ns(0.5) == 500  # bin [0, 1000), capped at max 500
    h.add(10**9)  # overflow bin: its quantile is the exact max
    assert h.quantile_ns(1.0) == 10**9
    assert h.quantile_ns(0.5) == 1_000  # the 2nd of 3 lies in [0, 1000): its upper edge
    assert LogHistogram().quantile_ns(0.5) is None


@pytest.mark.parametrize("bad, match", [
    (dict(lo_ns=0), "accepted 0 < lo_ns < hi_ns"),
    (dict(lo_ns=10, hi_ns=10), "accepted 0 < lo_ns < hi_ns"),
    (dict(bins_per_decade=0), "bins_per_decade: 0; accepted an integer >= 1"),
])
def test_histogram_rejects_bad_arguments(bad, match):
    with pytest.raises(ValueError, match=match):
        LogHistogram(**bad)


def test_histogram_rejects_a_bad_value_or_quantile():
    h = LogHistogram()
    with pytest.raises(ValueError, match="value_ns: -1; accepted a value >= 0"):
        h.add(-1)
    with pytest.raises(ValueError, match="p: 1.5; accepted 0 <= p <= 1"):
        h.quantile_ns(1.5)


def test_constant_latency_is_p50_p99_and_max():
    s = _run([3 * MS] * 100)
    assert _bound_ok(s["p50_ms"] * MS, 3 * MS) and _bound_ok(s["p99_ms"] * MS, 3 * MS)
    assert s["max_ms"] == 3.0
    assert s["missed"] == 0 and s["stale_steps"] == 0 and s["steps"] == 100
    assert s["commands"] == 100 and s["pending"] == 0 and s["untimed"] == 0
    # counter-example: two slow answers of 100 move p99 (the 99th smallest) and the max
    slow = _run([3 * MS] * 98 + [8 * MS] * 2)
    assert not _bound_ok(slow["p99_ms"] * MS, 3 * MS) and slow["max_ms"] == 8.0
    # one slow answer of 100 leaves p99 where it was, only the max sees it
    one = _run([3 * MS] * 99 + [8 * MS])
    assert _bound_ok(one["p99_ms"] * MS, 3 * MS) and one["max_ms"] == 8.0


def test_a_command_after_the_next_sample_is_due_is_missed():
    s = _run([DT - 1] * 10)  # just in time: taken before sample k+1 is due
    assert s["missed"] == 0
    late = _run([DT - 1] * 9 + [DT + 1])  # the last one 1 ns after its deadline
    assert late["missed"] == 1 and late["stale_steps"] == 0  # nothing was published after it
    worse = _run([DT + 1] * 10)
    assert worse["missed"] == 10 and worse["stale_steps"] == 9


def test_missed_is_judged_on_the_grid_not_on_the_publish_time():
    """Sample 3 goes out 5 ms late and is answered 6 ms later: latency 6 ms < dt, yet
    the answer comes 1 ms after sample 4 was due on the grid (missed); sample 4 goes out
    on time, so the plant did integrate step 3 without its answer (stale)."""
    lateness = [0] * 10
    lateness[3] = 5 * MS
    s = _run([2 * MS] * 3 + [6 * MS] + [2 * MS] * 6, lateness_ns=lateness)
    assert s["missed"] == 1 and s["stale_steps"] == 1
    assert s["max_ms"] == 6.0  # the latency is from its own publish time
    assert s["tick_late_max_ms"] == 5.0 and s["lost_periods"] == 0
    assert s["first_missed_step"] == s["last_missed_step"] == 3
    # counter-example: the same latencies with sample 3 on time miss nothing
    on_time = _run([2 * MS] * 3 + [6 * MS] + [2 * MS] * 6)
    assert on_time["missed"] == 0 and on_time["tick_late_max_ms"] == 0.0
    assert on_time["first_missed_step"] is None


def test_a_step_never_answered_is_missed_unless_the_run_ended_before_its_deadline():
    rec = LatencyRecorder(DT, origin_ns=0)
    for k in range(10):
        rec.sample_published(k, k * DT)
        if k < 9:
            rec.command_taken(k, k * DT + MS)
    rec.finish(9 * DT + 5 * MS)  # step 9's deadline (10 dt) not reached yet
    s = rec.summary()
    assert s["pending"] == 1 and s["missed"] == 0
    rec2 = LatencyRecorder(DT, origin_ns=0)
    for k in range(10):
        rec2.sample_published(k, k * DT)
        if k < 9:
            rec2.command_taken(k, k * DT + MS)
    rec2.finish(10 * DT + 1)  # past it: missed
    s2 = rec2.summary()
    assert s2["pending"] == 0 and s2["missed"] == 1
    # a step skipped by the controller (a newer one answered) is missed whatever the end
    s3 = _run([MS, None, MS, MS])
    assert s3["missed"] == 1 and s3["commands"] == 3 and s3["pending"] == 0


def test_period_jitter_of_alternating_periods():
    """Odd samples 0.5 ms late: every period is dt +- 0.5 ms."""
    lateness = [(k % 2) * 500 * US for k in range(101)]
    s = _run([MS] * 101, lateness_ns=lateness)
    assert _bound_ok(s["period_jitter_ms"] * MS, 500 * US)
    assert s["period_jitter_max_ms"] == 0.5
    assert _bound_ok(s["tick_late_p99_ms"] * MS, 500 * US)
    # counter-example: a regular grid has (almost) no jitter
    regular = _run([MS] * 101)
    assert regular["period_jitter_ms"] == 0.0 and regular["period_jitter_max_ms"] == 0.0
    assert not _bound_ok(regular["period_jitter_ms"] * MS, 500 * US)


def test_a_lost_period_moves_the_deadlines_with_the_timer():
    """The plant's timer skips a grid point at step 5 (a tick more than a period late):
    samples 5.. go out one period late, on the grid, and each answer, 2 ms after its
    sample, is in before the next tick: nothing missed, one lost period."""
    lateness = [0] * 5 + [DT] * 5
    s = _run([2 * MS] * 10, lateness_ns=lateness)
    assert s["lost_periods"] == 1 and s["missed"] == 0 and s["stale_steps"] == 0
    assert s["period_jitter_max_ms"] == 10.0 and s["tick_late_max_ms"] == 0.0
    assert _bound_ok(s["p99_ms"] * MS, 2 * MS)
    # counter-example: ticks late by less than a period keep the grid's deadlines, and
    # the same answers come after them
    half = _run([6 * MS] * 10, lateness_ns=[0] * 5 + [DT // 2] * 5)
    assert half["lost_periods"] == 0 and half["missed"] == 5
    assert (half["first_missed_step"], half["last_missed_step"]) == (5, 9)


def test_start_up_misses_are_told_apart():
    """Steps 0 and 1 answered late (start-up), the rest in time; settle_steps 3."""
    rec = LatencyRecorder(DT, origin_ns=0, settle_steps=3)
    for k in range(10):
        rec.sample_published(k, k * DT)
        rec.command_taken(k, k * DT + (15 * MS if k < 2 else MS))
    rec.finish(10 * DT)
    s = rec.summary()
    assert s["missed"] == 2 and s["missed_settled"] == 0
    assert (s["first_missed_step"], s["last_missed_step"]) == (0, 1)
    assert s["max_ms"] == 15.0 and s["max_settled_ms"] == 1.0
    assert _bound_ok(s["p99_settled_ms"] * MS, MS)
    # counter-example: a late answer after start-up counts in the settled figures too
    rec2 = LatencyRecorder(DT, origin_ns=0, settle_steps=3)
    for k in range(10):
        rec2.sample_published(k, k * DT)
        rec2.command_taken(k, k * DT + (15 * MS if k == 5 else MS))
    rec2.finish(10 * DT)
    s2 = rec2.summary()
    assert s2["missed_settled"] == 1 and s2["max_settled_ms"] == 15.0


def test_origin_defaults_to_sample_0_and_an_explicit_one_counts_from_there():
    rec = LatencyRecorder(DT)  # grid from sample 0's publish time, 7 ms
    rec.sample_published(0, 7 * MS)
    rec.command_taken(0, 7 * MS + DT - 1)  # in time for sample 1 (due 7 ms + dt)
    rec.sample_published(1, 7 * MS + DT)
    rec.finish(7 * MS + 2 * DT)  # step 1's deadline: reached, and it was never answered
    s = rec.summary()
    assert s["missed"] == 1 and s["pending"] == 0 and s["steps"] == 2
    # counter-example: the same events on a grid from 0 (7 ms earlier) miss step 0 too
    rec0 = LatencyRecorder(DT)
    rec0.start(0)
    rec0.sample_published(0, 7 * MS)
    rec0.command_taken(0, 7 * MS + DT - 1)
    rec0.sample_published(1, 7 * MS + DT)
    rec0.finish(7 * MS + 2 * DT)
    assert rec0.summary()["missed"] == 2


def test_a_command_older_than_the_window_is_untimed_and_missed():
    rec = LatencyRecorder(DT, origin_ns=0, window_steps=4)
    for k in range(10):
        rec.sample_published(k, k * DT)
    assert rec.command_taken(0, 10 * DT)  # step 0's publish time has left the window
    rec.command_taken(9, 9 * DT + MS)
    s = rec.summary()
    assert s["untimed"] == 1 and s["commands"] == 2 and s["max_ms"] == 1.0
    assert s["missed"] == 9  # 1..8 never answered, 0 untimed
    # counter-example: a window that still holds step 0 times it
    rec2 = LatencyRecorder(DT, origin_ns=0, window_steps=16)
    for k in range(10):
        rec2.sample_published(k, k * DT)
    rec2.command_taken(0, 10 * DT)
    assert rec2.summary()["untimed"] == 0 and rec2.summary()["max_ms"] == 100.0


def test_only_the_first_command_of_a_newer_step_counts():
    rec = LatencyRecorder(DT, origin_ns=0)
    rec.sample_published(0, 0)
    rec.sample_published(1, DT)
    assert rec.command_taken(1, DT + MS)
    assert not rec.command_taken(1, DT + 2 * MS)  # a second answer to step 1
    assert not rec.command_taken(0, DT + 3 * MS)  # older than the newest answered
    assert rec.summary()["commands"] == 1


def test_calls_after_finish_are_ignored():
    rec = LatencyRecorder(DT, origin_ns=0)
    rec.sample_published(0, 0)
    rec.finish(DT)
    rec.sample_published(1, DT)
    assert not rec.command_taken(0, DT + 1)
    assert rec.summary()["steps"] == 1 and rec.summary()["commands"] == 0


def test_bad_inputs_name_the_value_and_what_is_accepted():
    with pytest.raises(ValueError, match="dt_ns: 0; accepted an integer > 0"):
        LatencyRecorder(0)
    with pytest.raises(ValueError, match="window_steps: 1; accepted an integer >= 2"):
        LatencyRecorder(DT, window_steps=1)
    with pytest.raises(ValueError, match="settle_steps: -1; accepted an integer >= 0"):
        LatencyRecorder(DT, settle_steps=-1)
    rec = LatencyRecorder(DT)
    rec.sample_published(0, 0)
    with pytest.raises(ValueError, match=r"step 2 after step 0; accepted step 1 \(the next\)"):
        rec.sample_published(2, DT)
    with pytest.raises(ValueError, match="step 1 is ahead of the newest published sample "
                       r"\(step 0\)"):
        rec.command_taken(1, DT)
    with pytest.raises(ValueError, match="after step 0 was published; accepted only before"):
        rec.start(0)


class _ListRecorder(LatencyRecorder):
    """Counter-example: keeps every latency in a list (memory grows with the run)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.all_ns = []

    def command_taken(self, k, t_ns):
        self.all_ns.append(t_ns)
        return super().command_taken(k, t_ns)


def _growth_bytes(cls, short_steps=5_000, long_steps=15_000):
    """Traced memory of a recorder after ``long_steps`` minus after ``short_steps``."""
    rec = cls(DT, origin_ns=0)
    tracemalloc.start()
    try:
        sizes = []
        k = 0
        for n in (short_steps, long_steps):
            while k < n:
                t = k * DT
                rec.sample_published(k, t + (k % 7) * US)
                rec.command_taken(k, t + (1 + k % 13) * 100 * US)
                k += 1
            sizes.append(tracemalloc.get_traced_memory()[0])
    finally:
        tracemalloc.stop()
    return sizes[1] - sizes[0], rec


def test_memory_does_not_grow_with_the_run():
    growth, rec = _growth_bytes(LatencyRecorder)
    assert rec.summary()["steps"] == 15_000 and rec.summary()["missed"] == 0
    assert growth < 16_000, growth  # the ring (4096 steps) is full by then; nothing per step
    # counter-example: a list per step grows by ~8 bytes per step and more
    list_growth, _ = _growth_bytes(_ListRecorder)
    assert list_growth >= 16_000, list_growth


def test_summary_line_round_trips_and_a_malformed_one_is_named():
    s = _run([MS] * 5)
    line = format_line(s)
    assert line.startswith(LATENCY_PREFIX)
    log = ["[INFO] something", line, "IBEV_INPUTS {}"]
    assert parse_lines(log) == [s]
    with pytest.raises(ValueError, match="malformed IBEV_LATENCY line"):
        parse_lines([LATENCY_PREFIX + "{not json"])
    with pytest.raises(ValueError, match="is not a JSON object"):
        parse_lines([LATENCY_PREFIX + "[1, 2]"])
    assert all(v is None or isinstance(v, (int, float)) and math.isfinite(v)
               for v in s.values())
