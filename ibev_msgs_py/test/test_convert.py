"""Message <-> numpy conversions, tested on messages built directly (no rclpy.init)."""

import math
import sys

import numpy as np
import pytest

from ibev_msgs_py import procs

from ibev_msgs_py import contract, convert


@pytest.mark.parametrize("stamp_ns", [0, 1, 999_999_999, 1_000_000_000, 1_800_000_000_000,
                                      (2**31 - 1) * 1_000_000_000 + 5])
def test_stamp_round_trip_is_exact(stamp_ns):
    t = convert.ns_to_time(stamp_ns)
    assert convert.time_to_ns(t) == stamp_ns
    assert 0 <= t.nanosec < contract.NS_PER_S


@pytest.mark.parametrize("bad", [-1, 2**31 * 1_000_000_000])
def test_stamp_out_of_range_fails(bad):
    with pytest.raises(ValueError, match="stamp_ns"):
        convert.ns_to_time(bad)


def test_contract_stamps_of_many_steps_round_trip():
    dt_ns = contract.dt_ns_from_rate(100.0)
    for k in (0, 1, 7, 179_999):
        s = contract.stamp_ns(k, dt_ns)
        assert convert.time_to_ns(convert.ns_to_time(s)) == k * 10_000_000
        assert contract.nearest_step(s, dt_ns) == (k, 0)


@pytest.mark.parametrize("jitter_ns,expected", [(0, 5), (4_999_999, 5), (-5_000_000, 5),
                                                (5_000_000, 6)])
def test_nearest_step_rounds_a_jittered_stamp(jitter_ns, expected):
    off_ns = jitter_ns - (expected - 5) * 10_000_000
    assert contract.nearest_step(5 * 10_000_000 + jitter_ns, 10_000_000) == (expected, off_ns)
    with pytest.raises(ValueError, match="dt_ns must be > 0"):
        contract.nearest_step(0, 0)


def test_labelled_round_trip_is_bit_exact():
    rng = np.random.default_rng(3)
    names = ["omega_m_radps", "i_m_a", "soc_frac"]
    values = rng.normal(size=3) * 1e3
    var = rng.random(3)
    msg = convert.labelled_to_msg(123, names, values, var)
    lab = convert.labelled_from_msg(msg)
    assert lab.stamp_ns == 123
    assert lab.names == tuple(names)
    assert lab.values.dtype == np.float64
    np.testing.assert_array_equal(lab.values, values)  # float64, no rounding
    np.testing.assert_array_equal(lab.variances, var)
    np.testing.assert_array_equal(lab.select(["soc_frac", "omega_m_radps"]), values[[2, 0]])


def test_labelled_without_variances_and_missing_label():
    lab = convert.labelled_from_msg(convert.labelled_to_msg(0, ["a_v"], [1.5]))
    assert lab.variances is None
    assert lab.as_dict() == {"a_v": 1.5}
    with pytest.raises(KeyError, match="holds: a_v"):
        lab.select(["b_a"])


def test_labelled_length_mismatch_fails():
    with pytest.raises(ValueError, match="2 entries but names has 1"):
        convert.labelled_to_msg(0, ["a"], [1.0, 2.0])


def test_energy_round_trip():
    energy = {"E4_J": 1234.5678901234567, "E1_V2s": 0.1 + 0.2, "J1": 3.0}
    stamp, back = convert.energy_from_msg(convert.energy_to_msg(10, energy))
    assert stamp == 10
    assert back == energy


def test_joint_states_motor_speed_is_exact_output():
    y = 123.456789012345678
    msg = convert.joint_states_to_msg(5, ["motor", "wheel"], [math.nan, math.nan],
                                      [y, y / 8.0], [12.0, 96.0])
    js = convert.joint_states_from_msg(msg)
    assert js.motor_speed_radps == y
    assert js.velocity_of("wheel") == y / 8.0
    assert np.isnan(js.position_rad).all()
    with pytest.raises(KeyError, match="final_drive"):
        js.velocity_of("final_drive")


def test_joint_states_empty_fields_are_nan():
    from sensor_msgs.msg import JointState
    msg = JointState(name=["motor"])
    msg.velocity = [2.0]
    js = convert.joint_states_from_msg(msg)
    assert js.motor_speed_radps == 2.0
    assert np.isnan(js.effort_nm[0])


@pytest.mark.parametrize("i_b_a,status", [(25.0, 2), (-10.0, 1), (0.0, 3)])
def test_battery_sign_is_flipped_once(i_b_a, status):
    msg = convert.battery_to_msg(7, 72.5, i_b_a, 0.8, capacity_ah=100.0)
    assert msg.current == pytest.approx(-i_b_a)  # ROS sign: negative while discharging
    assert msg.power_supply_status == status
    back = convert.battery_from_msg(msg)
    assert back.i_b_a == pytest.approx(i_b_a)
    assert back.charge_ah == pytest.approx(80.0)
    assert back.soc_frac == pytest.approx(0.8)
    assert math.isnan(back.temp_c)


def test_command_round_trip_is_float64():
    u = 0.1234567890123456789
    cmd = convert.command_from_msg(convert.command_to_msg(42, u, 1.5, -3.25))
    assert (cmd.stamp_ns, cmd.u_c, cmd.u_unsat, cmd.x_i) == (42, u, 1.5, -3.25)


def test_speed_grade_motor_clock_end():
    assert convert.speed_from_msg(convert.speed_to_msg(3, 16.666666666666668)) == (
        3, 16.666666666666668)
    assert convert.grade_from_msg(convert.grade_to_msg(4, 0.05)) == (4, 0.05)
    assert convert.motor_from_msg(convert.motor_to_msg(5, 1.0, 2.0, 3.0)) == (5, 1.0, 2.0, 3.0)
    assert convert.clock_from_msg(convert.clock_to_msg(10_000_000)) == 10_000_000
    assert convert.end_from_msg(convert.end_to_msg(99, "flat")) == (99, "flat")
    assert convert.stamp_of(convert.speed_to_msg(8, 0.0)) == 8
    assert convert.stamp_of(convert.end_to_msg(9, "x")) == 9


def test_indices_round_trip():
    msg = convert.indices_to_msg(1, {"J1": 0.5, "missing_steps": 0, "note": "ok"})
    stamp, vals = convert.indices_from_msg(msg)
    assert stamp == 1 and vals == {"J1": 0.5, "missing_steps": 0.0, "note": "ok"}
    with pytest.raises(KeyError, match="other"):
        convert.indices_from_msg(msg, name="other")


def test_convert_does_not_import_rclpy():
    code = ("import sys, ibev_msgs_py.convert; "
            "sys.exit(1 if 'rclpy' in sys.modules else 0)")
    res = procs.run([sys.executable, "-c", code], 600.0)
    assert res.returncode == 0, res.describe()


def _builders(rng):
    """(name, build(out)) pairs of every *_to_msg with a refillable message, random values."""
    v = rng.normal(size=12)
    names5 = [f"x{i}_unit" for i in range(5)]
    energy = {f"E{i}_J": float(x) for i, x in enumerate(v)}
    t = int(rng.integers(0, 10**12))
    return [
        ("clock", lambda out: convert.clock_to_msg(t, out=out)),
        ("labelled", lambda out: convert.labelled_to_msg(t, names5, v[:5], v[5:10], out=out)),
        ("labelled3", lambda out: convert.labelled_to_msg(t, names5[:3], v[:3], out=out)),
        ("energy", lambda out: convert.energy_to_msg(t, energy, out=out)),
        ("joint_states", lambda out: convert.joint_states_to_msg(
            t, ["motor", "wheel", "final_drive"][:2 + int(v[0] > 0)], v[:3][:2 + int(v[0] > 0)],
            v[3:6][:2 + int(v[0] > 0)], v[6:9][:2 + int(v[0] > 0)], out=out)),
        ("battery", lambda out: convert.battery_to_msg(t, 300 + v[0], v[1], 0.5, 60.0, v[2], out=out)),
        ("motor", lambda out: convert.motor_to_msg(t, v[0], v[1], v[2], out=out)),
        ("command", lambda out: convert.command_to_msg(t, v[0], v[1], v[2], out=out)),
        ("grade", lambda out: convert.grade_to_msg(t, v[0], out=out)),
        ("speed", lambda out: convert.speed_to_msg(t, v[0], out=out)),
    ]


def test_refilled_messages_equal_fresh_ones():
    """``out=``: a message refilled over many calls (changing stamps, values, label sets and
    joint counts) is equal, field for field, to one built fresh from the same values."""
    rng = np.random.default_rng(11)
    outs = {}
    for _ in range(40):
        for name, build in _builders(rng):
            fresh = build(None)
            refilled = build(outs.get(name))
            if name in outs:
                assert refilled is outs[name]  # the same object, refilled
            outs[name] = refilled
            assert refilled == fresh, name


def test_refill_keeps_the_stamp_checks():
    msg = convert.speed_to_msg(5, 1.0)
    with pytest.raises(ValueError, match="stamp_ns must be >= 0"):
        convert.speed_to_msg(-1, 1.0, out=msg)
    with pytest.raises(ValueError, match="overflows"):
        convert.clock_to_msg(2**31 * convert.NS_PER_S, out=convert.clock_to_msg(0))
    with pytest.raises(ValueError, match="values has 2 entries but names has 3"):
        convert.labelled_to_msg(0, ["a", "b", "c"], [1.0, 2.0], out=convert.labelled_to_msg(0, ["a"], [1]))
