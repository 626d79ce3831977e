"""ibev_msgs_py.cdr and .wire against rclpy: the fields read from CDR equal rclpy's, field
for field, and the nodes' decoder from the bytes gives ``validate.decode`` of rclpy's
message, rejections and their text included."""

import math

import numpy as np
import pytest
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from ibev_msgs_py import cdr, contract, validate
from ibev_msgs_py.wire import WireDecoder

SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, 1.7976931348623157e308]


def _values(rng, n):
    v = rng.normal(scale=10.0 ** rng.integers(-3, 6), size=n).tolist()
    for i in range(n):
        if rng.random() < 0.2:
            v[i] = SPECIAL[int(rng.integers(len(SPECIAL)))]
    return v


def _random_msgs(rng):
    t = (int(rng.integers(0, 2**31)), int(rng.integers(0, 10**9)))
    frame = ["", "map", "bäse_link", "x" * int(rng.integers(0, 40))][int(rng.integers(4))]
    n = int(rng.integers(0, 7))
    js = JointState(name=[f"j{i}_ünit" if i % 2 else f"joint{i}" for i in range(n)])
    for field in ("position", "velocity", "effort"):
        if rng.random() < 0.7:  # otherwise empty (the padding case of Fast-CDR)
            setattr(js, field, _values(rng, n if rng.random() < 0.9 else int(rng.integers(0, 9))))
    v = Vector3Stamped()
    v.vector.x, v.vector.y, v.vector.z = _values(rng, 3)
    tw = TwistStamped()
    (tw.twist.linear.x, tw.twist.linear.y, tw.twist.linear.z,
     tw.twist.angular.x, tw.twist.angular.y, tw.twist.angular.z) = _values(rng, 6)
    clk = Clock()
    out = [clk, js, v, tw]
    for m in out:
        stamp = m.clock if isinstance(m, Clock) else m.header.stamp
        stamp.sec, stamp.nanosec = t
        if not isinstance(m, Clock):
            m.header.frame_id = frame
    return out


def _same(a, b):
    """Equal floats bit for bit (NaN is NaN), tuples/lists/arrays element-wise."""
    if isinstance(a, float) or isinstance(b, float):
        return np.float64(a).tobytes() == np.float64(b).tobytes()
    if isinstance(a, (str, int)):
        return a == b
    a, b = list(a), list(b)
    return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))


FIELDS = {
    Clock: ["clock.sec", "clock.nanosec"],
    JointState: ["header.stamp.sec", "header.stamp.nanosec", "name", "position", "velocity",
                 "effort"],
    Vector3Stamped: ["header.stamp.sec", "header.stamp.nanosec", "vector.x", "vector.y",
                     "vector.z"],
    TwistStamped: ["header.stamp.sec", "header.stamp.nanosec", "twist.linear.x"],
}


def _get(m, path):
    for part in path.split("."):
        m = getattr(m, part)
    return m


def _type_name(cls):
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


def test_fields_equal_rclpy_field_for_field():
    rng = np.random.default_rng(2026)
    checked = 0
    reader = {cls: cdr.Reader() for cls in FIELDS}
    for _ in range(300):
        for m in _random_msgs(rng):
            raw = serialize_message(m)
            ref = deserialize_message(raw, type(m))
            fields = reader[type(m)].read(raw, _type_name(type(m)))
            assert len(fields) == len(FIELDS[type(m)])
            for f, got in zip(FIELDS[type(m)], fields):
                assert _same(got, _get(ref, f)), (type(m).__name__, f)
            checked += 1
    assert checked == 1200


@pytest.mark.parametrize("cls", [Clock, JointState, Vector3Stamped, TwistStamped])
def test_odd_bytes_are_declined(cls):
    m = cls()
    if cls is JointState:
        m.name, m.position = ["motor"], [1.0]
    raw = serialize_message(m)
    name = _type_name(cls)
    cdr.Reader().read(raw, name)  # the bytes as sent are read
    for bad, why in ((raw[:-9], "truncated"), (b"\x00\x00" + raw[2:], "big-endian"),
                     (raw + bytes(16), "16 trailing bytes")):
        with pytest.raises(cdr.Decline):
            cdr.Reader().read(bad, name)


def _outcome(fn, *args):
    try:
        return fn(*args)
    except validate.Rejected as rej:
        return rej.reason, str(rej), rej.stamp_ns


#: The nodes' input topics and the message each carries.
NODE_INPUTS = {contract.CLOCK: 0, contract.JOINT_STATES: 1, contract.PLANT_STATE: 1,
               contract.ESTIMATE: 1, contract.MOTOR: 2, contract.COMMAND: 2,
               contract.GRADE_REFERENCE: 2, contract.SPEED_REFERENCE: 3}


def test_the_nodes_decoder_gives_validate_decode_of_rclpys_message():
    rng = np.random.default_rng(18)
    dec = WireDecoder(strict=True)
    outcomes = set()
    for i in range(300):
        msgs = _random_msgs(rng)
        js = msgs[1]
        if i % 3 == 0:  # contract joints, sometimes twice (strict: rejected)
            js.name = [["motor", "wheel", "final_drive", "motor"][int(rng.integers(4))]
                       for _ in range(len(js.name))]
        if i % 5 == 0:
            js.header.stamp.nanosec = 10 ** 9 + int(rng.integers(0, 10))  # strict: range
        for topic, idx in NODE_INPUTS.items():
            m = msgs[idx]
            raw = serialize_message(m)
            ref = _outcome(validate.decode, topic, deserialize_message(raw, type(m)))
            got = _outcome(dec.decode, topic, raw)
            assert _same_outcome(got, ref), (topic, got, ref)
            outcomes.add(ref[0] if isinstance(ref[0], str) else "accepted")
    assert {"accepted", "nonfinite", "range", "length", "unknown_joint"} <= outcomes
    assert dec.declined == {}


def _same_outcome(a, b):
    if isinstance(a[0], str) or isinstance(b[0], str):
        return a == b
    return (a[0] == b[0] and list(a[1]) == list(b[1])
            and _same(list(a[1].values()), list(b[1].values())))
