"""The one fast path (bytes -> checked values) against the rosbags reference it replaces.

* :class:`ibev_msgs_py.cdr.Reader` reads rclpy-serialized contract messages field for
  field as the rosbags typestore does;
* :class:`ibev_msgs_py.wire.WireDecoder` returns exactly what ``validate.decode`` returns
  on the rosbags object (both rules: the monitor's and the nodes'), or the same rejection
  with the same text;
* bytes it cannot read exactly (big-endian, truncated, long tails, bad strings) are
  declined;
* :class:`ibev_energy.monitor.bag.BagRecorder` with direct chunk appends writes the same
  files, byte for byte, as through rosbags' ``Writer.write``;
* :meth:`RunMonitor.feed_raw` gives the same report as :meth:`RunMonitor.feed`.

No rclpy context is needed (rclpy's serializer only).
"""

from __future__ import annotations

import json
import math
import struct
import zlib

import numpy as np
import pytest
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import BatteryState, JointState
from std_msgs.msg import Header

from ibev_energy.monitor import bag as bagio
from ibev_energy.monitor.monitor_core import MonitorConfig, Rejected, RunMonitor
from ibev_energy.monitor.monitor_synth import SynthSpec, synthetic_run
from ibev_msgs_py import cdr, contract, convert, validate
from ibev_msgs_py.wire import TYPE_OF as wire_types
from ibev_msgs_py.wire import WireDecoder

NAMES = ["motor", "wheel", "final_drive", "E4_J", "J4", "soc_frac", "", "ω_m_radps", "電流_a",
         "x" * 300, "J"]
SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e300, -1e-300, 2e15, -2e4]


def _f(rng, scale=1.0, p_special=0.1):
    if rng.random() < p_special:
        return float(SPECIAL[rng.integers(len(SPECIAL))])
    return float(rng.normal() * scale)


def _stamp(rng, hdr):
    hdr.stamp.sec = int(rng.integers(-5, 2 ** 31 - 1)) if rng.random() < 0.3 else \
        int(rng.integers(0, 1000))
    hdr.stamp.nanosec = int(rng.integers(0, 2 ** 32)) if rng.random() < 0.1 else \
        int(rng.integers(0, 100)) * 10_000_000
    hdr.frame_id = ["", "base", "é🚗", "y" * 37][int(rng.integers(4))]


def _length(rng, n):
    r = rng.random()
    if r < 0.15:
        return 0
    if r < 0.2:
        return int(rng.integers(0, 120))
    return n


def rand_joint_state(rng, names_pool, scale=10.0, p_special=0.1):
    m = JointState()
    _stamp(rng, m.header)
    n = int(rng.integers(0, 6)) if rng.random() < 0.9 else int(rng.integers(0, 60))
    m.name = [names_pool[int(rng.integers(len(names_pool)))] for _ in range(n)]
    m.position = [_f(rng, scale, p_special) for _ in range(_length(rng, n))]
    m.velocity = [_f(rng, scale, p_special) for _ in range(_length(rng, n))]
    m.effort = [_f(rng, scale, p_special) for _ in range(_length(rng, n))]
    return m


def rand_battery(rng):
    m = BatteryState()
    _stamp(rng, m.header)
    m.voltage, m.temperature, m.current = _f(rng, 80), _f(rng, 30), _f(rng, 100)
    m.charge, m.capacity, m.design_capacity = _f(rng, 50), _f(rng, 50), _f(rng, 50)
    m.percentage = float(rng.random()) if rng.random() < 0.9 else _f(rng)
    m.power_supply_status = int(rng.integers(0, 5))
    m.power_supply_health = int(rng.integers(0, 9))
    m.power_supply_technology = int(rng.integers(0, 9))
    m.present = bool(rng.random() < 0.5)
    m.cell_voltage = [_f(rng, 4) for _ in range(int(rng.integers(0, 4)) * (rng.random() < .3))]
    m.cell_temperature = [_f(rng, 30) for _ in range(int(rng.integers(0, 3)))]
    m.location = ["", "rear", "ü" * 5][int(rng.integers(3))]
    m.serial_number = ["", "SN-1", "z" * 13][int(rng.integers(3))]
    return m


def rand_vector3(rng, scale=1.0):
    m = Vector3Stamped()
    _stamp(rng, m.header)
    m.vector.x, m.vector.y, m.vector.z = _f(rng, scale), _f(rng, scale), _f(rng, scale)
    return m


def rand_twist(rng):
    m = TwistStamped()
    _stamp(rng, m.header)
    for v in (m.twist.linear, m.twist.angular):
        v.x, v.y, v.z = _f(rng, 30), _f(rng, 30), _f(rng, 30)
    return m


def rand_clock(rng):
    m = Clock()
    m.clock.sec = int(rng.integers(-2 ** 31, 2 ** 31))
    m.clock.nanosec = int(rng.integers(0, 2 ** 32))
    return m


def rand_header(rng):
    m = Header()
    _stamp(rng, m)
    return m


def rand_message(rng, topic):
    """A random message of ``topic``'s contract type, mostly plausible, sometimes bad."""
    if topic == contract.CLOCK:
        return rand_clock(rng)
    if topic == contract.JOINT_STATES:
        return rand_joint_state(rng, ["motor", "wheel", "final_drive"] * 8 + ["gear", ""],
                                scale=50.0, p_special=0.05)
    if topic in (contract.PLANT_STATE, contract.PLANT_ENERGY, contract.ESTIMATE):
        return rand_joint_state(rng, NAMES, scale=1e3, p_special=0.03)
    if topic == contract.BATTERY:
        return rand_battery(rng)
    if topic == contract.MOTOR:
        return rand_vector3(rng, 60)
    if topic == contract.COMMAND:
        return rand_vector3(rng, 0.6)
    if topic == contract.GRADE_REFERENCE:
        return rand_vector3(rng, 0.3)
    if topic in (contract.VEHICLE_SPEED, contract.SPEED_REFERENCE):
        return rand_twist(rng)
    if topic == contract.PROFILE_END:
        return rand_header(rng)
    raise KeyError(topic)


# --------------------------------------------------------------------------- helpers
def same(a, b) -> bool:
    """Equal, floats bit for bit (any NaN equals any NaN), sequences element-wise, dicts
    with the same keys in the same order."""
    if isinstance(a, dict) or isinstance(b, dict):
        return (isinstance(a, dict) and isinstance(b, dict) and list(a) == list(b)
                and same(list(a.values()), list(b.values())))
    if isinstance(a, (np.ndarray, list, tuple)) or isinstance(b, (np.ndarray, list, tuple)):
        a, b = list(a), list(b)
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, (float, np.floating)) or isinstance(b, (float, np.floating)):
        if not isinstance(a, (float, np.floating)) or not isinstance(b, (float, np.floating)):
            return False
        fa, fb = float(a), float(b)
        if math.isnan(fa) or math.isnan(fb):
            return math.isnan(fa) and math.isnan(fb)
        return struct.pack("<d", fa) == struct.pack("<d", fb)
    return type(a) is type(b) and a == b


def rosbags_fields(o, msgtype):
    """The rosbags object's fields in the layout of :class:`cdr.Reader`."""
    if msgtype == "rosgraph_msgs/msg/Clock":
        return (o.clock.sec, o.clock.nanosec)
    head = (o.header.stamp.sec, o.header.stamp.nanosec)
    if msgtype == "sensor_msgs/msg/JointState":
        return head + (tuple(o.name), o.position, o.velocity, o.effort)
    if msgtype == "geometry_msgs/msg/Vector3Stamped":
        return head + (o.vector.x, o.vector.y, o.vector.z)
    if msgtype == "geometry_msgs/msg/TwistStamped":
        return head + (o.twist.linear.x,)
    if msgtype == "sensor_msgs/msg/BatteryState":
        return head + (o.voltage, o.temperature, o.current, o.charge, o.percentage)
    raise KeyError(msgtype)


def reference(topic, raw, msgtype, strict=False):
    """``(stamp, values)`` of the reference path, or the Rejected."""
    try:
        return validate.decode(topic, bagio.deserialize(raw, msgtype), strict=strict)
    except Rejected as rej:
        return rej


def wire(dec, topic, raw):
    """``WireDecoder.decode``, or the Rejected it raises."""
    try:
        return dec.decode(topic, raw)
    except Rejected as rej:
        return rej


TOPICS = [t.name for t in contract.loop_topics()]


# --------------------------------------------------------------------------- parse
@pytest.mark.parametrize("topic", TOPICS)
def test_reader_equals_rosbags_field_for_field(topic):
    msgtype = contract.topic(topic).msg_type
    rng = np.random.default_rng(zlib.crc32(topic.encode()))
    reader = cdr.Reader()
    for _ in range(300):
        raw = serialize_message(rand_message(rng, topic))
        ref = rosbags_fields(bagio.deserialize(raw, msgtype), msgtype)
        got = reader.read(raw, msgtype)
        assert same(got, ref), (topic, got, ref)
        assert same(cdr.Reader().read(raw, msgtype), ref)  # without the stream's caches


def test_reader_reads_the_fast_cdr_padding_after_empty_sequences():
    # rclpy (Fast-CDR) appends 8 bytes after an empty trailing float64 sequence (bag.deserialize)
    m = JointState(name=["a", "bb"], position=[1.0, 2.0])
    raw = serialize_message(m)
    ts = bagio.typestore()
    plain = bytes(ts.serialize_cdr(bagio.deserialize(raw, "sensor_msgs/msg/JointState"),
                                   "sensor_msgs/msg/JointState"))
    assert len(raw) == len(plain) + 8
    for data in (raw, plain):
        f = cdr.Reader().read(data, "sensor_msgs/msg/JointState")
        assert f[2:] == (("a", "bb"), (1.0, 2.0), (), ())


def _typestore_bytes(msg, msgtype, little_endian=True):
    ts = bagio.typestore()
    obj = bagio.deserialize(serialize_message(msg), msgtype)
    return bytes(ts.serialize_cdr(obj, msgtype, little_endian=little_endian))


@pytest.mark.parametrize("msg,msgtype,topic", [
    (JointState(name=["motor"], position=[1.0], velocity=[2.0], effort=[3.0]),
     "sensor_msgs/msg/JointState", contract.JOINT_STATES),
    (Vector3Stamped(), "geometry_msgs/msg/Vector3Stamped", contract.MOTOR),
    (TwistStamped(), "geometry_msgs/msg/TwistStamped", contract.VEHICLE_SPEED),
    (BatteryState(voltage=72.0, percentage=0.5), "sensor_msgs/msg/BatteryState",
     contract.BATTERY),
    (Clock(), "rosgraph_msgs/msg/Clock", contract.CLOCK),
])
def test_odd_bytes_are_declined_and_the_reference_still_reads_big_endian(msg, msgtype, topic):
    good = serialize_message(msg)
    assert WireDecoder(strict=False).decode(topic, good) is not None
    big = _typestore_bytes(msg, msgtype, little_endian=False)
    assert big[:2] == b"\x00\x00"
    odd = {
        "big-endian": big,
        "truncated": good[:-9] if len(good) > 12 else good[:-1],
        "long tail": good + bytes(9),
        "encapsulation": b"\x00\x02" + good[2:],
        "short": good[:3],
    }
    for what, data in odd.items():
        for strict in (False, True):
            dec = WireDecoder(strict=strict)
            assert dec.decode(topic, data) is None, what
            assert dec.declined == {topic: 1}, what
        with pytest.raises(cdr.Decline):
            cdr.Reader().read(data, msgtype)
    # the reference path reads the big-endian message to the same values
    assert same(reference(topic, big, msgtype), reference(topic, good, msgtype))


def test_a_bad_string_is_declined():
    raw = bytearray(serialize_message(JointState(name=["motor"], position=[1.0])))
    # the name's NUL terminator (offset: 4 encapsulation + 8 stamp + 4+1+3 frame + 4 count
    # + 4 length + 5 "motor")
    at = 4 + 8 + 8 + 4 + 4 + 5
    assert raw[at] == 0 and bytes(raw[at - 5:at]) == b"motor"
    raw[at] = ord("x")
    assert WireDecoder().decode(contract.JOINT_STATES, bytes(raw)) is None
    raw[at] = 0
    raw[at - 1] = 0xff  # invalid UTF-8
    assert WireDecoder().decode(contract.JOINT_STATES, bytes(raw)) is None


# --------------------------------------------------------------------------- decode
def _same_result(got, ref):
    if isinstance(ref, Rejected):
        return (isinstance(got, Rejected) and (got.reason, str(got)) == (ref.reason, str(ref))
                and got.stamp_ns == ref.stamp_ns is not None)
    return (isinstance(got, tuple) and got[0] == ref[0] and type(got[0]) is int
            and list(got[1]) == list(ref[1])  # same keys, same order
            and same(list(got[1].values()), list(ref[1].values())))


@pytest.mark.parametrize("strict", [False, True], ids=["monitor", "nodes"])
@pytest.mark.parametrize("topic", TOPICS)
def test_decode_equals_the_reference_and_rejects_exactly_its_rejections(topic, strict):
    msgtype = contract.topic(topic).msg_type
    rng = np.random.default_rng(1000 + zlib.crc32(topic.encode()))
    dec = WireDecoder(strict=strict)
    accepted = rejected = 0
    for _ in range(400):
        raw = serialize_message(rand_message(rng, topic))
        ref = reference(topic, raw, msgtype, strict)
        got = wire(dec, topic, raw)
        # the same bytes again: the names cache and the sequence layout hit now
        assert _same_result(wire(dec, topic, raw), ref)
        assert _same_result(got, ref), (topic, got, ref)
        if isinstance(ref, Rejected):
            rejected += 1
        else:
            accepted += 1
    # the corpus exercises both sides
    assert accepted >= 40 and (rejected >= 20 or topic == contract.CLOCK and not strict), \
        (accepted, rejected)
    assert dec.declined == {}


def test_reference_end_and_unknown_topics_are_declined():
    dec = WireDecoder(strict=False)
    raw = serialize_message(Header(frame_id="flat"))
    assert contract.PROFILE_END not in wire_types and contract.PLANT_ENERGY in wire_types
    assert dec.decode(contract.PROFILE_END, raw) is None
    assert dec.decode("energy/indices", raw) is None
    assert dec.declined == {contract.PROFILE_END: 1, "energy/indices": 1}


def test_the_names_cache_follows_changed_names():
    dec = WireDecoder(strict=False)
    t = contract.PLANT_STATE
    js = "sensor_msgs/msg/JointState"
    a = _typestore_bytes(JointState(name=["i_m_a", "soc_frac"], position=[1.0, 0.5]), js)
    b = _typestore_bytes(JointState(name=["i_m_b", "soc_frac"], position=[2.0, 0.25]), js)
    c = _typestore_bytes(JointState(header=Header(frame_id="abcd"),
                                    name=["i_m_a", "soc_frac"], position=[3.0, 0.75]), js)
    assert dec.decode(t, a)[1] == {"i_m_a": 1.0, "soc_frac": 0.5}
    assert dec.decode(t, a)[1] == {"i_m_a": 1.0, "soc_frac": 0.5}
    assert dec.decode(t, b)[1] == {"i_m_b": 2.0, "soc_frac": 0.25}
    assert dec.decode(t, c)[1] == {"i_m_a": 3.0, "soc_frac": 0.75}
    # joint names: a cached good set, then an unknown joint in the same byte length
    j = contract.JOINT_STATES
    good = _typestore_bytes(JointState(name=["motor"], position=[0.0], velocity=[1.0]), js)
    bad = _typestore_bytes(JointState(name=["rotom"], position=[0.0], velocity=[1.0]), js)
    assert dec.decode(j, good)[1]["motor_omega_radps"] == 1.0
    assert _same_result(wire(dec, j, bad), reference(j, bad, js))
    assert wire(dec, j, bad).reason == "unknown_joint"


@pytest.mark.parametrize("topic", [contract.ESTIMATE, contract.JOINT_STATES])
def test_the_layout_cache_follows_changed_counts(topic):
    dec, reader = WireDecoder(strict=False), cdr.Reader()
    names = ["motor", "wheel"]
    seq = [([1.0, 2.0], [], []), ([1.0, 2.0], [3.0, 4.0], []), ([5.0, 6.0], [], []),
           ([], [], []), ([1.0, 2.0], [3.0, 4.0], [5.0, 6.0]), ([1.0, 2.0], [3.0], []),
           ([7.0, 8.0], [9.0, 1.0], [2.0, 3.0]), ([7.0, 8.0], [9.0, 1.0], [2.0, 3.0])]
    read_names, rejected = [], 0
    for pos, vel, eff in seq:
        # rosbags' encoding: zero padding (rclpy's padding bytes vary from message to
        # message, which only costs a names cache miss)
        raw = _typestore_bytes(JointState(name=names, position=pos, velocity=vel,
                                          effort=eff), "sensor_msgs/msg/JointState")
        ref = reference(topic, raw, "sensor_msgs/msg/JointState")
        assert _same_result(wire(dec, topic, raw), ref), (pos, vel, eff, ref)
        rejected += isinstance(ref, Rejected)
        read_names.append(reader.joint_state(raw)[2])
    # the names were read once: the cache hands out the same tuple
    assert all(n is read_names[0] for n in read_names)
    assert rejected  # some of these are rejected (lengths, NaN motor velocity)


def test_synthetic_run_is_decoded_without_a_decline():
    dec = WireDecoder(strict=False)
    n = 0
    for topic, msg in synthetic_run(SynthSpec(n_steps=30)):
        raw = serialize_message(msg)
        got = dec.decode(topic, raw)
        if topic in (contract.PROFILE_END, contract.PLANT_START):
            continue
        assert same(got, reference(topic, raw, contract.topic(topic).msg_type))
        n += 1
    # the once-per-run headers are not loop messages: the reference path takes them
    assert n == 30 * 10 and dec.declined == {contract.PROFILE_END: 1, contract.PLANT_START: 1}


# --------------------------------------------------------------------------- core
def test_feed_raw_gives_the_report_of_feed():
    spec = SynthSpec(n_steps=150)
    dec = WireDecoder(strict=False)
    cores = [RunMonitor(MonitorConfig(trace_points=0)) for _ in range(2)]
    t = contract.stamp_ns(20, spec.dt_ns)
    extra = [(contract.MOTOR, convert.motor_to_msg(t, math.nan, 1.0, 1.0)),  # rejections
             (contract.PLANT_STATE, convert.labelled_to_msg(t, ["a"], [1e16]))]
    for i, (topic, msg) in enumerate(list(synthetic_run(spec)) + extra):
        raw = serialize_message(msg)
        msgtype = contract.topic(topic).msg_type
        r0 = cores[0].feed(topic, bagio.deserialize(raw, msgtype), log_time_ns=i)
        r1, _ = cores[1].feed_raw(topic, raw, msgtype, dec, log_time_ns=i)
        assert (r0 is None) == (r1 is None) and str(r0) == str(r1)
    reps = [json.dumps(c.report(), sort_keys=True) for c in cores]
    assert reps[0] == reps[1]
    assert json.loads(reps[0])["rejected"] == {"plant/motor": {"nonfinite": 1},
                                               "plant/state": {"range": 1}}
    assert dec.declined == {}  # the once-per-run headers are not offered to it
    with pytest.raises(KeyError, match="'reference/end' is not a loop topic"):
        cores[1].feed_decoded(contract.PROFILE_END, 0, {})


# --------------------------------------------------------------------------- bag writer
def test_direct_appends_write_the_bytes_of_writer_write(tmp_path, monkeypatch):
    rng = np.random.default_rng(7)
    monkeypatch.setattr(bagio.time, "time_ns", lambda: 1_000)  # the run_meta log time
    topics = [(bagio.resolve("/", n), t) for n, t in bagio.recorded_topics()]
    recs = [bagio.BagRecorder(tmp_path / side / "bag", topics, {"x": 1}, direct=direct)
            for side, direct in (("a", True), ("b", False))]
    assert [r.direct for r in recs] == [True, False]
    payloads = [serialize_message(rand_message(rng, t)) for t in TOPICS]
    t_ns = 1_700_000_000_000_000_000
    total = 0
    for i in range(12000):  # > 1 MiB: crosses rosbags' own chunk closing too
        k = i % len(TOPICS)
        data = payloads[k] + (b"" if i % 7 else bytes(i % 5))
        total += len(data)
        got = [r.write(topics[k][0], data, log_time_ns=t_ns + (i // 3)) for r in recs]
        assert got[0] == got[1]
        if i % 1500 == 0:
            for r in recs:
                r.flush()
    assert total > 2 ** 20
    for r in recs:
        r.close()
    files = [sorted(p.name for p in (tmp_path / s / "bag").iterdir()) for s in ("a", "b")]
    assert files[0] == files[1] == ["bag.mcap", "metadata.yaml"]
    for name in files[0]:
        assert (tmp_path / "a" / "bag" / name).read_bytes() == \
            (tmp_path / "b" / "bag" / name).read_bytes(), name
    counts = bagio.topic_counts(tmp_path / "a" / "bag", "mcap")
    assert sum(counts.values()) == 12000 + 1  # + run_meta
    assert counts == {t: n for t, n in bagio.topic_counts(tmp_path / "a" / "bag").items() if n}
