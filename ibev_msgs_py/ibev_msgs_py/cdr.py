"""Reading the contract's CDR bytes without rclpy's message classes (pure, no rclpy).

rclpy turns every received message into an instance of its generated class (C conversion,
then a Python ``__init__`` per nested message): 11-17 us for the loop's small messages on
this machine, against 0.5-4 us for reading the same bytes with ``struct`` here. Two users:

* :func:`read` gives a *light message* (``__slots__`` classes below) with the attributes
  the project reads of a ``Clock``, ``JointState``, ``Vector3Stamped`` or
  ``TwistStamped`` (``header.stamp.sec``, ``name``, ``position``, ``vector.x``,
  ``twist.linear.x`` ...; sequences as tuples), the values bit-exact. The loop nodes
  subscribe raw and use it (``ibev_msgs_py.ros.IbevNode.sub``).
* :func:`parse` gives the plain field tuples; the energy monitor's one-pass decoder
  (``ibev_msgs_py.cdr_fast``) builds on them and on the helpers here.

Parsing is exact or declined (:class:`Decline`): encapsulation CDR_LE (``00 01``;
big-endian is declined), XCDR1 alignment relative to the end of the 4-byte encapsulation
header, every field of the type read, strings length-prefixed and NUL-terminated UTF-8,
and only the padding rclpy's serializer leaves after the last field: Fast-CDR sizes its
buffer as if every empty float64 sequence were 8-aligned (measured tails of a
``JointState``: 4, 8 or 12 bytes with one to three empty sequences, never more), so up
to :data:`TAIL_PER_EMPTY_F64` bytes per empty float64 sequence more than
:data:`MAX_TRAILING` (rosbags' own tolerance; measured for the other types: 0). A
declined message is read the usual way by the caller (rclpy or rosbags), so nothing the
fast path cannot read exactly changes what a node or the monitor does with it.
"""

from __future__ import annotations

import struct
from typing import Any, Callable, Dict, List, Tuple



#: Bytes accepted after the last field of a message without empty float64 sequences.
MAX_TRAILING = 3
#: Bytes more accepted per empty float64 sequence (Fast-CDR's pessimistic 8-alignment).
TAIL_PER_EMPTY_F64 = 8

_NS = 1_000_000_000
_U32 = struct.Struct("<I").unpack_from
_TIME = struct.Struct("<iI").unpack_from
_HEAD = struct.Struct("<iII").unpack_from  # stamp and the frame_id length
_CDR_LE = b"\x00\x01"
_VEC3 = struct.Struct("<3d").unpack_from
_TWIST = struct.Struct("<6d").unpack_from
#: BatteryState after the header: 7 float32, 3 uint8, bool (32 bytes, no padding).
_BATTERY = struct.Struct("<7f3B?").unpack_from
#: ... followed by the usual rest: no cell voltages or temperatures (two counts 0), empty
#: location and serial number (length 1, NUL, padding, length 1, NUL): 53 bytes.
_BATTERY_USUAL = struct.Struct("<7f3B?IIIB3xIB").unpack_from
_BATTERY_USUAL_SIZE = struct.calcsize("<7f3B?IIIB3xIB")
_BATTERY_USUAL_TAIL = (0, 0, 1, 0, 1, 0)
_F64_1 = struct.Struct("<d").unpack_from
_F64: Dict[int, Callable] = {}
_F32: Dict[int, Callable] = {}
_CACHED_COUNTS = 64


class Decline(Exception):
    """The bytes are not the exact common case; use the reference path."""


def _unpacker(cache: Dict[int, Callable], code: str, n: int) -> Callable:
    f = cache.get(n)
    if f is None:
        f = struct.Struct(f"<{n}{code}").unpack_from
        if n <= _CACHED_COUNTS:
            cache[n] = f
    return f


def _string(b: bytes, p: int) -> Tuple[str, int]:
    """The CDR string at 4-aligned offset ``p`` and the offset after it."""
    n = _U32(b, p)[0]
    end = p + 4 + n
    if n < 1 or end > len(b) or b[end - 1] != 0:
        raise Decline(f"bad string at offset {p}")
    return b[p + 4:end - 1].decode(), end


def _header(b: bytes) -> Tuple[int, int, str, int]:
    """``(sec, nanosec, frame_id, offset after it)`` of a message starting with a Header."""
    if len(b) < 17 or not b.startswith(_CDR_LE):
        raise Decline("not CDR_LE or too short")
    sec, nsec, n = _HEAD(b, 4)
    if n == 1 and b[16] == 0:  # the usual empty frame_id
        return sec, nsec, "", 17
    frame, p = _string(b, 12)
    return sec, nsec, frame, p


def _names(b: bytes, p: int) -> Tuple[Tuple[str, ...], int]:
    p = (p + 3) & -4
    count = _U32(b, p)[0]
    p += 4
    if p + 5 * count > len(b):
        raise Decline(f"name count {count} does not fit")
    out: List[str] = []
    for _ in range(count):
        s, p = _string(b, (p + 3) & -4)
        out.append(s)
    return tuple(out), p


def _f64s(b: bytes, p: int) -> Tuple[Tuple[float, ...], int]:
    p = (p + 3) & -4
    count = _U32(b, p)[0]
    p += 4
    if not count:
        return (), p
    p = ((p + 3) & -8) + 4  # 8-aligned relative to the encapsulation header
    if p + 8 * count > len(b):
        raise Decline(f"float64 count {count} does not fit")
    return _unpacker(_F64, "d", count)(b, p), p + 8 * count


def _f32s(b: bytes, p: int) -> Tuple[Tuple[float, ...], int]:
    p = (p + 3) & -4
    count = _U32(b, p)[0]
    p += 4
    if p + 4 * count > len(b):
        raise Decline(f"float32 count {count} does not fit")
    return (_unpacker(_F32, "f", count)(b, p) if count else ()), p + 4 * count


def _end(b: bytes, p: int, allowed: int = MAX_TRAILING) -> None:
    if not 0 <= len(b) - p <= allowed:
        raise Decline(f"{len(b) - p} bytes after the last field (accepted: {allowed})")


def _js_end(b: bytes, p: int, pos, vel, eff) -> None:
    if len(b) - p > MAX_TRAILING:
        empty = (not pos) + (not vel) + (not eff)
        _end(b, p, MAX_TRAILING + TAIL_PER_EMPTY_F64 * empty)


def _at8(p: int) -> int:
    return ((p + 3) & -8) + 4


def _layout(p: int, counts: Tuple[int, int, int]):
    """One ``struct`` layout of three float64 sequences of ``counts`` starting at ``p``:
    ``(end offset, unpack_from, counts, slice of each sequence)``; the count of a sequence
    is the item just before its slice."""
    fmt, idx, slices = "<", 0, []
    for count in counts:
        q = (p + 3) & -4
        fmt += "x" * (q - p) + "I"
        p = q + 4
        idx += 1
        if count:
            q = ((p + 3) & -8) + 4
            fmt += "x" * (q - p) + f"{count}d"
            p = q + 8 * count
        slices.append(slice(idx, idx + count))
        idx += count
    return (p, struct.Struct(fmt).unpack_from, tuple(counts)) + tuple(slices)


def _vector3(b: bytes) -> Tuple[int, int, float, float, float]:
    sec, nsec, _, p = _header(b)
    p = _at8(p)
    _end(b, p + 24)
    x, y, z = _VEC3(b, p)
    return sec, nsec, x, y, z


# --------------------------------------------------------------------------- plain parse
def parse_clock(b: bytes) -> Tuple[int, int]:
    """``rosgraph_msgs/Clock``: ``(sec, nanosec)``."""
    if len(b) < 12 or not b.startswith(_CDR_LE):
        raise Decline("not CDR_LE or too short")
    _end(b, 12)
    return _TIME(b, 4)


def parse_header(b: bytes) -> Tuple[int, int, str]:
    """``std_msgs/Header``: ``(sec, nanosec, frame_id)``."""
    sec, nsec, frame, p = _header(b)
    _end(b, p)
    return sec, nsec, frame


def parse_joint_state(b: bytes) -> Tuple[int, int, str, Tuple[str, ...], Tuple[float, ...],
                                         Tuple[float, ...], Tuple[float, ...]]:
    """``sensor_msgs/JointState``: ``(sec, nanosec, frame_id, name, position, velocity,
    effort)``."""
    sec, nsec, frame, p = _header(b)
    names, p = _names(b, p)
    pos, p = _f64s(b, p)
    vel, p = _f64s(b, p)
    eff, p = _f64s(b, p)
    _js_end(b, p, pos, vel, eff)
    return sec, nsec, frame, names, pos, vel, eff


def parse_vector3_stamped(b: bytes) -> Tuple[int, int, str, float, float, float]:
    """``geometry_msgs/Vector3Stamped``: ``(sec, nanosec, frame_id, x, y, z)``."""
    sec, nsec, frame, p = _header(b)
    p = _at8(p)
    x, y, z = _VEC3(b, p)
    _end(b, p + 24)
    return sec, nsec, frame, x, y, z


def parse_twist_stamped(b: bytes) -> Tuple[Any, ...]:
    """``geometry_msgs/TwistStamped``: ``(sec, nanosec, frame_id, lx, ly, lz, ax, ay, az)``."""
    sec, nsec, frame, p = _header(b)
    p = _at8(p)
    vals = _TWIST(b, p)
    _end(b, p + 48)
    return (sec, nsec, frame) + vals


def parse_battery_state(b: bytes) -> Tuple[Any, ...]:
    """``sensor_msgs/BatteryState``: ``(sec, nanosec, frame_id, voltage, temperature,
    current, charge, capacity, design_capacity, percentage, power_supply_status,
    power_supply_health, power_supply_technology, present, cell_voltage, cell_temperature,
    location, serial_number)``."""
    sec, nsec, frame, p = _header(b)
    p = (p + 3) & -4
    scalars = _BATTERY(b, p)
    p += 32
    cell_v, p = _f32s(b, p)
    cell_t, p = _f32s(b, p)
    location, p = _string(b, (p + 3) & -4)
    serial, p = _string(b, (p + 3) & -4)
    _end(b, p)
    return (sec, nsec, frame) + scalars + (cell_v, cell_t, location, serial)


_PARSERS = {
    "rosgraph_msgs/msg/Clock": parse_clock,
    "std_msgs/msg/Header": parse_header,
    "sensor_msgs/msg/JointState": parse_joint_state,
    "geometry_msgs/msg/Vector3Stamped": parse_vector3_stamped,
    "geometry_msgs/msg/TwistStamped": parse_twist_stamped,
    "sensor_msgs/msg/BatteryState": parse_battery_state,
}


def parse(raw, msgtype: str) -> Tuple[Any, ...]:
    """Fields of one message of ``msgtype`` in declaration order (nested messages
    flattened, sequences as tuples).

    Raises
    ------
    Decline
        Not exactly parseable here (big-endian, truncated, bad string, long tail).
    KeyError
        ``msgtype`` is not one of the contract types handled here.
    """
    fn = _PARSERS[msgtype]
    try:
        return fn(bytes(raw))
    except (struct.error, UnicodeDecodeError) as exc:
        raise Decline(str(exc)) from None


# --------------------------------------------------------------------------- light messages
class Time:
    """``builtin_interfaces/Time`` as read from CDR (attributes only)."""

    __slots__ = ("sec", "nanosec")

    def __init__(self, sec: int, nanosec: int):
        self.sec, self.nanosec = sec, nanosec


class Header:
    """``std_msgs/Header`` as read from CDR (attributes only)."""

    __slots__ = ("stamp", "frame_id")

    def __init__(self, sec: int, nanosec: int, frame_id: str):
        self.stamp, self.frame_id = Time(sec, nanosec), frame_id


class Vector3:
    __slots__ = ("x", "y", "z")

    def __init__(self, x: float, y: float, z: float):
        self.x, self.y, self.z = x, y, z


class Clock:
    """``rosgraph_msgs/Clock`` as read from CDR."""

    __slots__ = ("clock",)

    def __init__(self, sec: int, nanosec: int):
        self.clock = Time(sec, nanosec)


class JointState:
    """``sensor_msgs/JointState`` as read from CDR (sequences as tuples)."""

    __slots__ = ("header", "name", "position", "velocity", "effort")

    def __init__(self, sec, nanosec, frame_id, name, position, velocity, effort):
        self.header = Header(sec, nanosec, frame_id)
        self.name, self.position, self.velocity, self.effort = name, position, velocity, effort


class Vector3Stamped:
    """``geometry_msgs/Vector3Stamped`` as read from CDR."""

    __slots__ = ("header", "vector")

    def __init__(self, sec, nanosec, frame_id, x, y, z):
        self.header = Header(sec, nanosec, frame_id)
        self.vector = Vector3(x, y, z)


class Twist:
    __slots__ = ("linear", "angular")

    def __init__(self, lx, ly, lz, ax, ay, az):
        self.linear, self.angular = Vector3(lx, ly, lz), Vector3(ax, ay, az)


class TwistStamped:
    """``geometry_msgs/TwistStamped`` as read from CDR."""

    __slots__ = ("header", "twist")

    def __init__(self, sec, nanosec, frame_id, lx, ly, lz, ax, ay, az):
        self.header = Header(sec, nanosec, frame_id)
        self.twist = Twist(lx, ly, lz, ax, ay, az)


#: msgtype -> light class built from the fields :func:`parse` returns (same order).
LIGHT = {
    "rosgraph_msgs/msg/Clock": Clock,
    "sensor_msgs/msg/JointState": JointState,
    "geometry_msgs/msg/Vector3Stamped": Vector3Stamped,
    "geometry_msgs/msg/TwistStamped": TwistStamped,
}


def read(raw, msgtype: str):
    """A light message of ``msgtype`` (one of :data:`LIGHT`) with the attributes of the
    rosidl class that the project reads (``header.stamp.sec``, ``name``, ``position``,
    ``vector.x``, ``twist.linear.x``, ``clock.nanosec`` ...), values bit-exact.

    Raises
    ------
    Decline
        As :func:`parse`: the caller deserializes the bytes the usual way instead.
    """
    return LIGHT[msgtype](*parse(raw, msgtype))
