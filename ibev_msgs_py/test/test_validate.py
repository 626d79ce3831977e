"""Input validation of the loop nodes (pure, no ROS): values, stamps, counters, throttle,
and the input-counter records of ``run/input_counts``."""

import io
import json
import math

import pytest

from ibev_msgs_py import contract, convert, inputs_report, validate
from ibev_msgs_py.validate import InputGuard, Rejected

DT = 10_000_000  # 100 Hz


# --------------------------------------------------------------------------- tables
def test_the_energy_monitor_uses_the_one_table_vocabulary_and_decoder():
    from ibev_energy.monitor import monitor_core

    assert monitor_core.LIMITS is validate.LIMITS  # one table, not a copy
    assert monitor_core.REJECT_REASONS is validate.REJECT_REASONS
    assert monitor_core.KNOWN_JOINTS is validate.KNOWN_JOINTS
    assert monitor_core.Rejected is Rejected
    assert monitor_core.BurstThrottle is validate.BurstThrottle
    # the monitor's rules are the lenient form: a name twice, a nanosec >= 1e9 pass there
    twice = convert.labelled_to_msg(0, ["a", "a"], [1.0, 2.0])
    assert monitor_core.decode(contract.PLANT_STATE, twice) == (0, {"a": 2.0})
    assert _reason(contract.PLANT_STATE, twice)[0] == "unknown_joint"
    late = convert.speed_to_msg(0, 1.0)
    late.header.stamp.nanosec = 1_500_000_000
    assert monitor_core.decode(contract.SPEED_REFERENCE, late) == (1_500_000_000,
                                                                   {"speed_mps": 1.0})
    assert _reason(contract.SPEED_REFERENCE, late)[0] == "range"


def test_rejected_accepts_only_the_vocabulary():
    with pytest.raises(ValueError, match="reason 'bogus' is not accepted; accepted: nonfinite"):
        Rejected("bogus", "x")
    assert Rejected("range", "x").reason == "range"


# --------------------------------------------------------------------------- values
def _reason(topic, msg):
    with pytest.raises(Rejected) as info:
        validate.decode(topic, msg)
    return info.value.reason, str(info.value)


@pytest.mark.parametrize("topic,msg,reason,match", [
    (contract.COMMAND, convert.command_to_msg(0, math.nan, 0.0, 0.0), "nonfinite", "u_c"),
    (contract.COMMAND, convert.command_to_msg(0, math.inf, 0.0, 0.0), "nonfinite", "inf"),
    (contract.COMMAND, convert.command_to_msg(0, 5.0, 0.0, 0.0), "range", "u_c"),
    (contract.COMMAND, convert.command_to_msg(0, 0.1, 0.0, 1e300), "range", "integrator"),
    (contract.SPEED_REFERENCE, convert.speed_to_msg(0, 1e9), "range", "twist.linear.x"),
    (contract.SPEED_REFERENCE, convert.speed_to_msg(0, -math.inf), "nonfinite", "-inf"),
    (contract.GRADE_REFERENCE, convert.grade_to_msg(0, 2.0), "range", "grade"),
    (contract.GRADE_REFERENCE, convert.grade_to_msg(0, math.nan), "nonfinite", "grade"),
    (contract.JOINT_STATES, convert.joint_states_to_msg(0, ["motor", "tail"], [0, 0], [1, 1],
                                                        [0, 0]), "unknown_joint", "tail"),
    (contract.JOINT_STATES, convert.joint_states_to_msg(0, ["motor", "motor"], [0, 0], [1, 1],
                                                        [0, 0]), "unknown_joint", "twice"),
    (contract.JOINT_STATES, convert.joint_states_to_msg(0, ["motor"], [0], [math.nan], [0]),
     "nonfinite", "motor.velocity is NaN"),
    (contract.JOINT_STATES, convert.joint_states_to_msg(0, ["motor"], [0], [1e6], [0]),
     "range", "motor.velocity"),
    (contract.ESTIMATE, convert.labelled_to_msg(0, ["a", "b"], [1.0, math.nan]), "nonfinite",
     r"estimator/state\[b\]"),
    (contract.ESTIMATE, convert.labelled_to_msg(0, ["a"], [1.0], [math.inf]), "nonfinite",
     "variance"),
    (contract.PLANT_STATE, convert.labelled_to_msg(0, ["a"], [1e16]), "range", "1e"),
    (contract.MOTOR, convert.motor_to_msg(0, 1.0, 1.0, 1e5), "range", "V_b"),
    (contract.BATTERY, convert.battery_to_msg(0, 72.0, 1.0, 2.0), "range", "percentage"),
])
def test_bad_values_are_rejected_with_the_monitors_reason(topic, msg, reason, match):
    got, text = _reason(topic, msg)
    assert got == reason
    assert __import__("re").search(match, text), text


def test_wrong_array_lengths_are_length():
    js = convert.joint_states_to_msg(0, ["motor", "wheel"], [0, 0], [1, 1], [0, 0])
    js.velocity = [1.0]
    assert _reason(contract.JOINT_STATES, js)[0] == "length"
    lab = convert.labelled_to_msg(0, ["a", "b"], [1.0, 2.0])
    lab.position = [1.0]
    assert _reason(contract.ESTIMATE, lab) == ("length", "length: estimator/state: labelled "
                                               "vector has 2 names but 1 positions")
    lab = convert.labelled_to_msg(0, ["a", "b"], [1.0, 2.0], [0.0, 0.0])
    lab.velocity = [0.0]
    assert _reason(contract.PLANT_STATE, lab)[0] == "length"


def test_good_messages_decode_bit_exactly():
    u = 0.1 + 0.2  # not a short decimal
    stamp, vals = validate.decode(contract.COMMAND, convert.command_to_msg(3 * DT, u, 1.5, -2.0))
    assert stamp == 3 * DT and vals == {"u_c": u, "u_unsat": 1.5, "x_i": -2.0}
    js = convert.joint_states_to_msg(DT, ["motor", "wheel"], [math.nan, 1.0], [100.0 / 3, math.nan],
                                     [2.5, math.nan])
    stamp, vals = validate.decode(contract.JOINT_STATES, js)
    assert validate.motor_output(vals, "velocity") == 100.0 / 3
    assert validate.motor_output(vals, "effort") == 2.5
    lab = convert.labelled_to_msg(0, ["x", "y", "z"], [1.0 / 3, 2.0, 3.0])
    _, vals = validate.decode(contract.ESTIMATE, lab)
    arr = validate.select_labels(vals, ("z", "x"), contract.ESTIMATE)
    assert arr.tolist() == [3.0, 1.0 / 3]
    # the paper forms of plant/energy may be NaN (J4 of the simple models)
    _, vals = validate.decode(contract.PLANT_ENERGY, convert.energy_to_msg(DT, {"J4": math.nan,
                                                                               "E4_J": 1.0}))
    assert math.isnan(vals["J4"])
    assert validate.decode(contract.CLOCK, convert.clock_to_msg(7 * DT)) == (7 * DT, {})
    assert validate.decode(contract.PROFILE_END, convert.end_to_msg(9 * DT, "flat"))[0] == 9 * DT


def test_node_requirements_name_what_is_missing():
    _, vals = validate.decode(contract.JOINT_STATES,
                              convert.joint_states_to_msg(0, ["wheel"], [0], [1], [0]))
    with pytest.raises(Rejected, match="no 'motor' joint") as info:
        validate.motor_output(vals, "velocity")
    assert info.value.reason == "unknown_joint"
    _, vals = validate.decode(contract.JOINT_STATES,
                              convert.joint_states_to_msg(0, ["motor"], [0], [1], [math.nan]))
    with pytest.raises(Rejected, match="motor.effort") as info:
        validate.motor_output(vals, "effort")
    assert info.value.reason == "nonfinite"
    with pytest.raises(ValueError, match="field: 'speed' is not accepted"):
        validate.motor_output(vals, "speed")
    with pytest.raises(Rejected, match=r"labels \['b'\] missing; it holds: a") as info:
        validate.select_labels({"a": 1.0}, ("a", "b"), contract.ESTIMATE)
    assert info.value.reason == "unknown_joint"
    with pytest.raises(Rejected, match=r"u_c = 0.9 outside \[-0.5, 0.5\]") as info:
        validate.check_duty(0.9, -0.5, 0.5)
    assert info.value.reason == "range"
    assert validate.check_duty(0.5, -0.5, 0.5) == 0.5


def test_a_stamp_with_nanosec_out_of_range_is_range():
    msg = convert.speed_to_msg(0, 1.0)
    msg.header.stamp.nanosec = 2_000_000_000
    assert _reason(contract.SPEED_REFERENCE, msg)[0] == "range"


def test_unknown_topic_is_a_key_error():
    with pytest.raises(KeyError, match="not a contract input topic"):
        validate.decode("energy/indices", None)


# --------------------------------------------------------------------------- stamps
def _why(fn, *args, **kw):
    with pytest.raises(Rejected) as info:
        fn(*args, **kw)
    return info.value.reason


def test_stamp_checks_in_order():
    g = InputGuard(DT, origin_ns=0)
    t = "plant/joint_states"
    assert [g.step(t, k * DT) for k in (0, 1, 2)] == [0, 1, 2]
    assert _why(g.step, t, -DT) == "stale"  # before the origin
    assert _why(g.step, t, 3 * DT + DT // 4 + 1) == "off_grid"
    assert g.step(t, 3 * DT + DT // 4) == 3  # a quarter period of jitter is on the grid
    assert _why(g.step, t, 1 * DT) == "duplicate"  # a copy of a received (consumed) step
    assert _why(g.step, t, 2 * DT, consumed_k=2) == "duplicate"
    assert _why(g.step, t, 9 * DT, horizon_k=4) == "out_of_order"  # ahead in lock-step
    assert g.step(t, 6 * DT) == 6  # realtime: a hole at 4, 5
    assert _why(g.step, t, 4 * DT, consumed_k=4) == "stale"  # never received, already passed
    assert _why(g.step, t, 5 * DT, consumed_k=4) == "out_of_order"  # hole, not yet passed
    assert g.step(t, 7 * DT, consumed_k=6, horizon_k=7) == 7
    # topics are independent
    assert g.step("control/command", 1 * DT) == 1
    assert g.newest(t) == 7 and g.newest("clock") is None


def test_lock_step_stamps_are_exact():
    g = InputGuard(DT, tolerance_ns=0)
    assert _why(g.step, contract.JOINT_STATES, DT + 1) == "off_grid"
    assert g.step(contract.JOINT_STATES, DT) == 1
    with pytest.raises(ValueError, match=r"tolerance_ns must be in \[0, 2500000\]"):
        InputGuard(DT, tolerance_ns=DT // 2)


def test_a_rejected_stamp_records_nothing():
    g = InputGuard(DT)
    t = contract.COMMAND
    _why(g.step, t, 5 * DT, horizon_k=0)
    assert g.newest(t) is None
    assert g.step(t, 0) == 0 and g.step(t, DT) == 1


def test_realtime_origin_is_the_first_accepted_stamp():
    t0 = 1_700_000_000_123_000_000
    g = InputGuard(DT, origin_ns=None)
    assert g.step_of("x", t0 + 5) == 0 and g.origin_ns is None  # step_of records nothing
    assert g.step(contract.JOINT_STATES, t0) == 0 and g.origin_ns == t0
    assert g.step(contract.JOINT_STATES, t0 + 3 * DT + 100) == 3
    assert _why(g.step, contract.COMMAND, t0 - DT) == "stale"
    assert _why(g.step, contract.COMMAND, t0 + DT // 2) == "off_grid"


def test_reference_end_is_taken_once():
    g = InputGuard(DT)
    assert _why(g.once, contract.PROFILE_END, -DT) == "stale"
    assert _why(g.once, contract.PROFILE_END, 5 * DT + DT // 2) == "off_grid"
    assert g.once(contract.PROFILE_END, 99 * DT) == 99 * DT
    with pytest.raises(Rejected, match="sent once; already have stamp 990000000 ns \\(this one: "
                                       "the same stamp\\)") as info:
        g.once(contract.PROFILE_END, 99 * DT)
    assert info.value.reason == "duplicate"
    assert _why(g.once, contract.PROFILE_END, 50 * DT) == "duplicate"
    # realtime before any sample: no grid to check yet, the end does not fix the origin
    rt = InputGuard(DT, origin_ns=None)
    assert rt.once(contract.PROFILE_END, 12345) == 12345 and rt.origin_ns is None


def test_memory_of_received_steps_is_ranges_and_bounded():
    s = validate._Steps(max_ranges=3)
    for k in range(1000):
        s.add(k)
    assert (s.lo, s.hi) == ([0], [999])
    for k in (1002, 1004, 1003):  # fills the hole 1003 and joins 1002..1004
        s.add(k)
    assert (s.lo, s.hi) == ([0, 1002], [999, 1004])
    s.add(1001)
    assert (s.lo, s.hi) == ([0, 1001], [999, 1004])
    s.add(1000)
    assert (s.lo, s.hi) == ([0], [1004])
    for k in (1010, 1020, 1030):
        s.add(k)
    assert s.lo == [1010, 1020, 1030]  # the oldest ranges are forgotten
    assert 500 not in s and 1020 in s and s.newest == 1030
    s.add(5)  # older than everything kept: forgotten at once
    assert 5 not in s


def test_counters_and_one_warning_per_burst():
    lines, now = [], [0.0]
    g = InputGuard(DT, quiet_s=2.0, log=lines.append, now_s=lambda: now[0])
    for _ in range(3):
        g.reject(contract.COMMAND, Rejected("nonfinite", "u_c is NaN"))
    now[0] = 1.9
    g.reject(contract.CLOCK, Rejected("duplicate", "step 3"))  # same burst (quiet < 2 s)
    assert len(lines) == 1 and "rejected control/command: nonfinite: u_c is NaN" in lines[0]
    now[0] = 3.9  # 2 s quiet: a new burst, which says how many the last one did not log
    assert g.reject(contract.CLOCK, Rejected("stale", "before the origin")) is True
    assert len(lines) == 2 and "previous burst: 3 more not logged" in lines[1]
    assert g.counts() == {"clock": {"duplicate": 1, "stale": 1},
                          "control/command": {"nonfinite": 3}}
    assert g.rejected_total == 5
    assert g.summary("/car1/plant") == {"node": "/car1/plant", "rejected": g.counts(),
                                        "rejected_total": 5}


def test_guard_parameters_are_checked():
    with pytest.raises(ValueError, match="dt_ns must be > 0, got 0"):
        InputGuard(0)
    with pytest.raises(ValueError, match="quiet_s must be > 0"):
        InputGuard(DT, quiet_s=0.0)
    with pytest.raises(ValueError, match="max_ranges must be >= 1"):
        InputGuard(DT, max_ranges=0)


# --------------------------------------------------------------------------- inputs_report
def _record(node, rejected, **extra):
    total = sum(sum(r.values()) for r in rejected.values())
    return json.dumps({"node": node, "rejected": rejected, "rejected_total": total, **extra})


def _msg(*statuses):
    """A duck-typed DiagnosticArray of ``(name, {key: value})`` statuses."""
    from types import SimpleNamespace as NS
    return NS(status=[NS(name=name, values=[NS(key=k, value=v) for k, v in kv.items()])
                      for name, kv in statuses])


KEY = "inputs_json"


@pytest.mark.parametrize("text", [
    "{not json", "[1, 2]", None,
    '{"node": "/x", "rejected": {}, "rejected_total": 3}',  # does not add up
    '{"node": "/x", "rejected": {"t": {"r": -1}}, "rejected_total": -1}',
    '{"node": "/x", "rejected": {"t": {"r": true}}, "rejected_total": 1}',
    '{"rejected": {}, "rejected_total": 0}',  # no node
    '{"node": "/x", "rejected": {}, "rejected_total": 0, "dropped": {"t": -1}}',
    '{"node": "/x", "rejected": {}, "rejected_total": 0, "stand_in": [1]}',
])
def test_a_malformed_record_is_refused(text):
    assert inputs_report.parse_record(text) is None


def test_records_of_a_message_and_the_malformed_ones():
    msg = _msg(("/plant", {KEY: _record("/plant", {"control/command": {"nonfinite": 2}})}),
               ("/profile", {KEY: _record("/profile", {})}),
               ("/x", {KEY: "{truncated"}),
               ("/y", {"other": "1"}),  # no record key
               ("/z", {KEY: _record("/not_z", {})}))  # the status is not the record's node
    good, bad = inputs_report.records_from_msg(msg)
    assert [r["node"] for r in good] == ["/plant", "/profile"]
    assert good[0]["rejected"] == {"control/command": {"nonfinite": 2}}
    assert good[0]["dropped"] == good[0]["stand_in"] == {} and bad == 3


def test_report_fields_sum_the_nodes_and_name_the_missing_ones():
    recs = {r["node"]: r for r in (
        inputs_report.parse_record(_record("/plant", {"control/command": {"duplicate": 1,
                                                                          "nonfinite": 2}})),
        inputs_report.parse_record(_record("/controller", {"estimator/state": {"stale": 4}},
                                           dropped={"reference/speed": 3},
                                           stand_in={"plant/motor": 5})),
        inputs_report.parse_record(_record("/profile", {})))}
    out = inputs_report.report_fields(recs, 2, expected=("/plant", "/estimator", "/profile",
                                                         "/controller"))
    assert out == {
        "input_rejections": {"/controller": {"estimator/state": {"stale": 4}},
                             "/plant": {"control/command": {"duplicate": 1, "nonfinite": 2}},
                             "/profile": {}},
        "input_rejections_total": 7, "input_rejections_malformed": 2,
        "input_dropped": {"/controller": {"reference/speed": 3}}, "input_dropped_total": 3,
        "input_stand_ins": {"/controller": {"plant/motor": 5}},
        "input_counts_missing": ["/estimator"]}
    assert "input_counts_missing" not in inputs_report.report_fields(recs, 0)


def test_a_guard_summary_round_trips_through_the_message():
    pytest.importorskip("rclpy")
    from ibev_msgs_py.convert import input_counts_to_msg
    g = InputGuard(DT)
    g.reject(contract.CLOCK, Rejected("off_grid", "x"))
    msg = input_counts_to_msg(g.summary("/profile"))
    assert msg.status[0].level == msg.status[0].WARN
    good, bad = inputs_report.records_from_msg(msg)
    assert bad == 0 and good == [{"node": "/profile", "rejected": {"clock": {"off_grid": 1}},
                                  "rejected_total": 1, "dropped": {},
                                  "stand_in": {}}]
    clean = input_counts_to_msg(InputGuard(DT).summary("/plant"))
    assert clean.status[0].level == clean.status[0].OK


def test_print_input_summaries_one_line_per_node_with_a_guard():
    pytest.importorskip("rclpy")
    from ibev_msgs_py.ros import print_input_summaries

    class Fake:
        def __init__(self, summary):
            self._s = summary

        def input_summary(self):
            if isinstance(self._s, Exception):
                raise self._s
            return self._s

    buf = io.StringIO()
    n = print_input_summaries([Fake({"node": "/a", "rejected": {}, "rejected_total": 0}),
                               Fake(None), Fake(RuntimeError("dead context")), object()], buf)
    assert n == 1
    assert buf.getvalue() == 'IBEV_INPUTS {"node": "/a", "rejected": {}, "rejected_total": 0}\n'


def test_dropped_buffer_counts_reach_the_report():
    g = InputGuard(DT)
    buf = {contract.stamp_ns(k, DT): float(k) for k in range(600)}
    assert g.bound(contract.SPEED_REFERENCE, buf, contract.stamp_ns(599, DT), 40) == 559
    rec = inputs_report.parse_record(json.dumps(g.summary("/controller")))
    rep = inputs_report.report_fields({"/controller": rec}, 0)
    assert rep["input_dropped"] == {"/controller": {"reference/speed": 559}}
    assert rep["input_dropped_total"] == 559
    assert inputs_report.report_fields({}, 0)["input_dropped"] == {}


def test_oldest_unanswered_names_the_step_and_what_it_waits_for():
    from ibev_msgs_py.validate import oldest_unanswered
    held = {"state": {30: 1.0, 20: 1.0}, "ref": {20: 5.0, 10: 5.0}, "motor": {40: 0.1}}
    primary = ("state", "ref")
    # step 10 is answered: the oldest held beyond it is 20, which has state and reference
    assert oldest_unanswered(held, primary, 10, None) == {
        "armed": True, "stamp_ns": 20, "has": ["state", "ref"], "waits_for": ["motor"]}
    # 30 has a state only
    assert oldest_unanswered(held, primary, 20, None)["waits_for"] == ["ref", "motor"]
    # a motor sample alone is no step to answer; nothing else is held beyond 30
    assert oldest_unanswered(held, primary, 30, None) is None
    # the run's last step answered: not waiting, whatever is held
    assert oldest_unanswered(held, primary, 20, 20) is None
    # what lies beyond the run's end does not count
    assert oldest_unanswered({"state": {30: 1.0}, "ref": {}}, primary, 10, 20) is None
    # nothing answered yet (None or -1)
    for none_yet in (None, -1):
        assert oldest_unanswered(held, primary, none_yet, None)["stamp_ns"] == 10
    # not armed: said even with nothing held
    assert oldest_unanswered({"state": {}, "ref": {}}, primary, None, None, armed=False) == {
        "armed": False, "stamp_ns": None, "has": [], "waits_for": ["ref", "state"]}

