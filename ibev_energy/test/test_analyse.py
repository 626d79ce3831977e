"""Monitor core and ibev-analyse: analytic synthetic runs, rejections, counters, CLI."""

import json
import math

import numpy as np
import pytest
from sensor_msgs.msg import JointState

from ibev_energy.monitor import analyse
from ibev_energy.monitor.monitor_core import (BurstThrottle, Decimator, MonitorConfig, Rejected,
                                              RunMonitor, decode)
from ibev_energy.monitor.monitor_synth import SynthSpec, synthetic_run, write_synthetic_bag
from ibev_msgs_py import contract, convert


def run_monitor(spec, messages=None, **cfg):
    mon = RunMonitor(MonitorConfig(rate_hz=spec.rate_hz, **cfg))
    rejections = []
    for topic, msg in (synthetic_run(spec) if messages is None else messages):
        rej = mon.feed(topic, msg)
        if rej is not None:
            rejections.append((topic, rej.reason))
    return mon, rejections


@pytest.mark.parametrize("with_plant_energy", [True, False])
@pytest.mark.parametrize("rate_hz", [100.0, 50.0])
def test_synthetic_run_matches_closed_form(with_plant_energy, rate_hz):
    spec = SynthSpec(n_steps=150, rate_hz=rate_hz, with_plant_energy=with_plant_energy)
    mon, rej = run_monitor(spec)
    assert rej == []
    rep = mon.report()
    for key, value in spec.expected().items():
        assert rep[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
    assert rep["complete"] is True
    assert rep["energy_source"] == ("plant" if with_plant_energy else "sampled")
    assert rep["missing_steps"] == 0 and rep["duplicate_steps"] == 0
    assert rep["last_step"] == spec.n_steps - 1
    if not with_plant_energy:
        assert math.isnan(rep["J4"]) and "J4" in rep["unavailable"]
        assert math.isnan(rep["friction_brake_Wh"])


def test_plant_energy_preferred_and_sampled_reported_alongside():
    spec = SynthSpec(n_steps=100)
    rep = run_monitor(spec)[0].report()
    # plant bookkeeping covers [0, t_N]; the sampled trapezoid [t_0, t_{N-1}]
    n, dt = spec.n_steps, spec.dt_s
    assert rep["E3_Wh"] == pytest.approx(spec.v_m_v * spec.i_m_a * n * dt / 3600.0, rel=1e-12)
    assert rep["sampled"]["E3_Wh"] == pytest.approx(
        spec.v_m_v * spec.i_m_a * (n - 1) * dt / 3600.0, rel=1e-12)
    assert rep["E4_regen_Wh"] == 0.0 and rep["sampled"]["E4_regen_Wh"] == 0.0


def test_regen_split_at_zero_crossing():
    # battery power +P for the first half, -P after: traction and regen each ~half
    spec = SynthSpec(n_steps=101, with_plant_energy=False)
    msgs = []
    for topic, msg in synthetic_run(spec):
        if topic == contract.BATTERY:
            k = convert.stamp_of(msg) // spec.dt_ns
            sign = 1.0 if k < 50 else (0.0 if k == 50 else -1.0)
            msg = convert.battery_to_msg(convert.stamp_of(msg), 72.0, sign * 50.0, 0.9)
        msgs.append((topic, msg))
    rep = run_monitor(spec, msgs)[0].report()
    p_w = 72.0 * 50.0
    # 49 full intervals at +P plus half of the one ending at the zero sample
    assert rep["E4_traction_Wh"] == pytest.approx(49.5 * p_w * spec.dt_s / 3600.0, rel=1e-12)
    assert rep["E4_regen_Wh"] == pytest.approx(rep["E4_traction_Wh"], rel=1e-12)
    assert rep["E4_Wh"] == pytest.approx(0.0, abs=1e-9)


def _motor(k, dt_ns, i=50.0, v=36.0, vb=72.0):
    return contract.MOTOR, convert.motor_to_msg(k * dt_ns, i, v, vb)


def _bad_joint_lengths(t):
    msg = JointState(header=convert.header(t), name=["motor", "wheel"])
    msg.position, msg.velocity, msg.effort = [0.0, 0.0], [1.0], [0.0, 0.0]
    return msg


@pytest.mark.parametrize("topic,make,reason", [
    (contract.MOTOR, lambda t: convert.motor_to_msg(t, math.nan, 36.0, 72.0), "nonfinite"),
    (contract.MOTOR, lambda t: convert.motor_to_msg(t, 50.0, math.inf, 72.0), "nonfinite"),
    (contract.MOTOR, lambda t: convert.motor_to_msg(t, 1e30, 36.0, 72.0), "range"),
    (contract.COMMAND, lambda t: convert.command_to_msg(t, 1.5, 1.5, 0.0), "range"),
    (contract.VEHICLE_SPEED, lambda t: convert.speed_to_msg(t, -1e6), "range"),
    (contract.BATTERY, lambda t: convert.battery_to_msg(t, 72.0, 10.0, 7.0), "range"),
    (contract.JOINT_STATES, _bad_joint_lengths, "length"),
    (contract.JOINT_STATES, lambda t: convert.joint_states_to_msg(
        t, ["motor", "gearbox"], [0, 0], [1, 1], [0, 0]), "unknown_joint"),
    (contract.PLANT_ENERGY, lambda t: convert.energy_to_msg(t, {"E4_J": math.nan}), "nonfinite"),
    (contract.ESTIMATE, lambda t: convert.labelled_to_msg(t, ["a"], [1.0], [math.inf]),
     "nonfinite"),
    (contract.MOTOR, lambda t: convert.motor_to_msg(t + 3_000_000, 50.0, 36.0, 72.0), "off_grid"),
])
def test_bad_messages_rejected_and_counted(topic, make, reason):
    spec = SynthSpec(n_steps=60)
    t_bad = 20 * spec.dt_ns
    msgs = []
    for tp, msg in synthetic_run(spec):
        shift = spec.dt_ns if tp == contract.PLANT_ENERGY else 0
        if tp == topic and convert.stamp_of(msg) == t_bad + shift:
            msgs.append((tp, make(convert.stamp_of(msg))))  # the bad copy arrives first ...
        msgs.append((tp, msg))  # ... then the good one, which must still be accepted
    mon, rej = run_monitor(spec, msgs)
    assert rej == [(topic, reason)]
    rep = mon.report()
    assert rep["rejected"] == {topic: {reason: 1}}
    assert rep["missing_steps"] == 0
    clean = run_monitor(spec)[0].report()
    for key in ("E1_V2s", "E3_Wh", "E4_Wh", "J1", "speed_rmse_kmh", "distance_km", "soc_end"):
        assert rep[key] == clean[key], key  # integrals untouched by the bad message


def test_nan_allowed_where_the_contract_says_so():
    t = 0
    _, vals = decode(contract.BATTERY, convert.battery_to_msg(t, 72.0, 1.0, 0.5))  # temp NaN
    assert math.isnan(vals["temp_c"]) and vals["i_b_a"] == pytest.approx(1.0)
    _, e = decode(contract.PLANT_ENERGY, convert.energy_to_msg(t, {"J4": math.nan, "E4_J": 1.0}))
    assert math.isnan(e["J4"]) and e["E4_J"] == 1.0
    with pytest.raises(Rejected, match="motor.velocity is NaN"):
        decode(contract.JOINT_STATES, convert.joint_states_to_msg(
            t, ["motor"], [0.0], [math.nan], [0.0]))


def test_duplicates_out_of_order_stale_and_missing():
    spec = SynthSpec(n_steps=300)
    dt = spec.dt_ns
    msgs = []
    for topic, msg in synthetic_run(spec):
        stamp = convert.clock_from_msg(msg) if topic == contract.CLOCK else convert.stamp_of(msg)
        k = stamp // dt
        if topic == contract.MOTOR and k in (100, 101):
            continue  # two missing motor samples
        msgs.append((topic, msg))
        if topic == contract.MOTOR and k == 50:
            msgs.append((topic, msg))          # duplicate
        if topic == contract.MOTOR and k == 120:
            msgs.append(_motor(100, dt))        # late (within the window), never seen
        if topic == contract.MOTOR and k == 290:
            msgs.append(_motor(10, dt))         # far too late: already finalised
    mon, rej = run_monitor(spec, msgs, window_steps=50)
    assert rej == [(contract.MOTOR, "duplicate"), (contract.MOTOR, "out_of_order"),
                   (contract.MOTOR, "stale")]
    rep = mon.report()
    assert rep["missing_steps"] == 2 and rep["missing_by_topic"] == {contract.MOTOR: 2}
    assert rep["duplicate_steps"] == 1 and rep["duplicates_by_topic"] == {contract.MOTOR: 1}
    assert rep["rejected_total"] == 3
    assert rep["complete"] is True
    # complete = reached the end; what never arrived is said next to it (live and bag alike)
    assert rep["lossless"] is False and "2 (topic, step) pair(s)" in rep["loss"]
    assert "lossless" not in run_monitor(spec, list(synthetic_run(spec)))[0].report()


def test_incomplete_run_reports_how_far_it_got():
    spec = SynthSpec(n_steps=100)
    msgs = list(synthetic_run(spec))
    cut = next(i for i, (tp, m) in enumerate(msgs)
               if tp == contract.MOTOR and convert.stamp_of(m) == 40 * spec.dt_ns)
    mon, _ = run_monitor(spec, msgs[:cut])  # stopped during step 40
    rep = mon.report(complete=False)
    assert rep["complete"] is False and not mon.is_finished()
    assert rep["last_step"] == 39 and rep["steps"] == 40
    assert rep["missing_steps"] == 0  # the step in flight is not counted as missing
    assert rep["E4_Wh"] == pytest.approx(spec.plant_energy(40)["E4_J"] / 3600.0, rel=1e-12)


def test_finish_waits_for_final_plant_energy():
    spec = SynthSpec(n_steps=30)
    mon = RunMonitor(MonitorConfig(rate_hz=spec.rate_hz))
    msgs = list(synthetic_run(spec))
    for topic, msg in msgs[:-1]:
        mon.feed(topic, msg)
    assert msgs[-1][0] == contract.PLANT_ENERGY and not mon.is_finished()
    mon.feed(*msgs[-1])
    assert mon.is_finished()


def test_the_end_can_come_before_the_last_sample_of_another_topic():
    """DDS does not order topics: the final books can arrive before the last estimate.
    ``is_finished`` says the run reached its end, ``all_at_end`` that every topic has its
    last step too."""
    spec = SynthSpec(n_steps=30)
    mon = RunMonitor(MonitorConfig(rate_hz=spec.rate_hz))
    msgs = list(synthetic_run(spec))
    last = spec.n_steps - 1
    late = next(i for i, (tp, m) in enumerate(msgs) if tp == contract.ESTIMATE
                and convert.stamp_of(m) == last * spec.dt_ns)
    for topic, msg in msgs[:late] + msgs[late + 1:]:
        mon.feed(topic, msg)
    assert mon.is_finished() and not mon.all_at_end()
    assert mon.counters()["missing_by_topic"] == {contract.ESTIMATE: 1}
    mon.feed(*msgs[late])
    assert mon.all_at_end() and mon.report(complete=True)["missing_steps"] == 0


@pytest.mark.parametrize("with_start", [True, False])
def test_realtime_origin_is_the_start_else_the_first_stamp(with_start):
    """With ``plant/start`` the origin is its stamp; a foreign bag without one takes the
    first stamp."""
    spec = SynthSpec(n_steps=50)
    offset = 1_700_000_000 * contract.NS_PER_S + 123  # a driver's epoch clock

    def shifted():
        for topic, msg in synthetic_run(spec):
            if topic == contract.CLOCK or (topic == contract.PLANT_START and not with_start):
                continue
            hdr = msg if topic in (contract.PROFILE_END, contract.PLANT_START) else msg.header
            t = convert.time_to_ns(hdr.stamp) + offset
            hdr.stamp = convert.ns_to_time(t)
            yield topic, msg

    mon, rej = run_monitor(spec, shifted(), origin_ns=None)
    rep = mon.report()
    assert rej == [] and rep["steps"] == 50 and rep["complete"] is True
    assert rep["speed_rmse_kmh"] == pytest.approx(0.36, rel=1e-9)
    assert mon.origin_ns == offset


def test_memory_bounded_by_window():
    spec = SynthSpec(n_steps=2000)
    mon = RunMonitor(MonitorConfig(rate_hz=spec.rate_hz, window_steps=30))
    peak = 0
    for topic, msg in synthetic_run(spec):
        mon.feed(topic, msg)
        peak = max(peak, len(mon._pending))
    assert peak <= 32
    assert mon.report()["steps"] == 2000


def test_burst_throttle_one_warning_per_burst():
    th = BurstThrottle(quiet_s=1.0)
    times = [0.0, 0.1, 0.2, 0.5, 3.0, 3.1, 10.0]
    assert [th.hit(t) for t in times] == [True, False, False, False, True, False, True]
    with pytest.raises(ValueError, match="quiet_s"):
        BurstThrottle(0.0)


def test_decimator_bounded_and_even():
    dec = Decimator(("i",), max_points=100)
    for i in range(10_000):
        dec.add((float(i),))
    kept = dec.arrays()["i"]
    assert len(kept) < 100
    assert np.all(np.diff(kept) == dec.stride) and kept[0] == 0.0


@pytest.mark.parametrize("kwargs,match", [
    (dict(rate_hz=0.5), "rate_hz"),
    (dict(origin_ns=-1), "origin_ns"),
    (dict(window_steps=1), "window_steps"),
])
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MonitorConfig(**kwargs)


def test_analyse_bag_equals_live_monitor(tmp_path):
    spec = SynthSpec(n_steps=120)
    write_synthetic_bag(tmp_path / "bag", spec, run_meta={"estimator": "kalman"})
    rep, mon = analyse.analyse_bag(tmp_path / "bag")
    live = run_monitor(spec)[0].report()
    for key, value in live.items():
        if key in ("wall_s", "model", "estimator"):
            continue
        assert rep[key] == value or (isinstance(value, float) and math.isnan(value)
                                     and math.isnan(rep[key])), key
    assert rep["estimator"] == "kalman" and rep["bag_reader"] == "rosbags"
    assert rep["wall_s"] >= 0.0


def test_cli_json_and_plots(tmp_path, capsys):
    spec = SynthSpec(n_steps=80)
    write_synthetic_bag(tmp_path / "bag", spec, namespace="/car1")
    assert analyse.main([str(tmp_path / "bag"), "--json", "--plots", str(tmp_path / "plots")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["steps"] == 80 and out["complete"] is True and out["J4"] is None
    assert len(list((tmp_path / "plots").glob("*.png"))) == 7


def test_cli_missing_bag_fails(tmp_path):
    with pytest.raises(SystemExit):
        analyse.main([str(tmp_path / "missing")])


def test_soc_end_from_plant_energy_when_booked():
    spec = SynthSpec(n_steps=20)
    msgs = []
    for topic, msg in synthetic_run(spec):
        if topic == contract.PLANT_ENERGY:
            t = convert.stamp_of(msg)
            energy = dict(spec.plant_energy(t // spec.dt_ns), soc_frac=spec.soc(t // spec.dt_ns))
            msg = convert.energy_to_msg(t, energy)
        msgs.append((topic, msg))
    rep = run_monitor(spec, msgs)[0].report()
    assert rep["soc_end"] == spec.soc(spec.n_steps)  # state after the last step
    assert run_monitor(spec)[0].report()["soc_end"] == spec.soc(spec.n_steps - 1)


def test_foreign_vehicle_bag_without_metadata(tmp_path):
    """A bag as a real vehicle would leave it: contract sample topics only (no plant/energy,
    plant/state or clock), epoch stamps, 50 Hz, no run_meta; serialized with rosbags."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from ibev_energy.monitor import bag as bagio

    ts = bagio.typestore()
    T = ts.types
    n, dt_ns, t0 = 200, 20_000_000, 1_765_000_000 * contract.NS_PER_S
    i_m, v_m, v_b = 40.0, 30.0, 70.0

    def hdr(k):
        t = t0 + k * dt_ns
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=t // contract.NS_PER_S, nanosec=t % contract.NS_PER_S), frame_id="")

    def vec3(k, x, y, z):
        return T["geometry_msgs/msg/Vector3Stamped"](
            header=hdr(k), vector=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z))

    def twist(k, v):
        V = T["geometry_msgs/msg/Vector3"]
        tw = T["geometry_msgs/msg/Twist"](linear=V(x=v, y=0.0, z=0.0),
                                          angular=V(x=0.0, y=0.0, z=0.0))
        return T["geometry_msgs/msg/TwistStamped"](header=hdr(k), twist=tw)

    rng = np.random.default_rng(5)
    with Writer(tmp_path / "vehicle", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {name: w.add_connection(f"/car7/{name}", ty, typestore=ts) for name, ty in (
            (contract.MOTOR, "geometry_msgs/msg/Vector3Stamped"),
            (contract.VEHICLE_SPEED, "geometry_msgs/msg/TwistStamped"),
            (contract.SPEED_REFERENCE, "geometry_msgs/msg/TwistStamped"),
            (contract.COMMAND, "geometry_msgs/msg/Vector3Stamped"))}
        for k in range(n):
            jitter = int(rng.integers(-1000, 1000))  # a driver's clock is not exact
            v = 10.0 + 0.01 * k
            for name, msg in ((contract.MOTOR, vec3(k, i_m, v_m, v_b)),
                              (contract.VEHICLE_SPEED, twist(k, v)),
                              (contract.SPEED_REFERENCE, twist(k, v + 0.5)),
                              (contract.COMMAND, vec3(k, 0.4, 0.4, 0.0))):
                msg.header.stamp.nanosec = max(0, msg.header.stamp.nanosec + jitter)
                w.write(conns[name], t0 + k * dt_ns, ts.serialize_cdr(msg, msg.__msgtype__))
    rep, _ = analyse.analyse_bag(tmp_path / "vehicle")
    assert rep["rate_inferred"] is True and rep["rate_hz"] == pytest.approx(50.0, rel=1e-4)
    assert rep["energy_source"] == "sampled" and rep["steps"] == n
    assert rep["missing_steps"] == 0 and rep["rejected"] == {}
    span_s = (n - 1) * dt_ns * 1e-9
    assert rep["E3_Wh"] == pytest.approx(v_m * i_m * span_s / 3600.0, rel=1e-9)
    assert rep["E1_V2s"] == pytest.approx(v_m ** 2 * span_s, rel=1e-9)
    assert math.isnan(rep["E4_Wh"]) and "E4_Wh" in rep["unavailable"]  # no battery topic
    assert rep["speed_rmse_kmh"] == pytest.approx(1.8, rel=1e-9)


def test_distance_from_plant_books_when_present():
    spec = SynthSpec(n_steps=20)
    msgs = []
    for topic, msg in synthetic_run(spec):
        if topic == contract.PLANT_ENERGY:
            t = convert.stamp_of(msg)
            msg = convert.energy_to_msg(t, dict(spec.plant_energy(t // spec.dt_ns),
                                                distance_m=123.0 * t / 1e9))
        msgs.append((topic, msg))
    rep = run_monitor(spec, msgs)[0].report()
    assert rep["distance_km"] == pytest.approx(0.123 * spec.n_steps * spec.dt_s, rel=1e-12)
    assert run_monitor(spec)[0].report()["distance_km"] == pytest.approx(
        spec.expected()["distance_km"], rel=1e-12)  # sampled sum without the label
