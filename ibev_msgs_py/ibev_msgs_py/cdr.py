"""The byte layout of the contract's CDR messages, read into plain fields (pure, no rclpy).

:class:`Reader` turns the bytes of a ``Clock``, ``JointState``, ``Vector3Stamped``,
``TwistStamped`` or ``BatteryState`` into the field tuples that
:func:`ibev_msgs_py.validate.values` checks, bit-exact; :mod:`ibev_msgs_py.wire` joins the
two. Parsing is exact or declined (:class:`Decline`): encapsulation CDR_LE (``00 01``;
big-endian is declined), XCDR1 alignment relative to the end of the 4-byte encapsulation
header, every field of the type read (also those the contract does not use), strings
length-prefixed and NUL-terminated UTF-8, and only the padding rclpy's serializer leaves
after the last field: Fast-CDR sizes its buffer as if every empty float64 sequence were
8-aligned (measured tails of a ``JointState``: 4, 8 or 12 bytes with one to three empty
sequences, never more), so up to :data:`TAIL_PER_EMPTY_F64` bytes per empty float64
sequence more than :data:`MAX_TRAILING` (rosbags' own tolerance; measured for the other
types: 0). Declined bytes are read the usual way by the caller (rclpy or rosbags).
"""

from __future__ import annotations

import struct
from typing import Any, Callable, Dict, List, Optional, Tuple

#: Bytes accepted after the last field of a message without empty float64 sequences.
MAX_TRAILING = 3
#: Bytes more accepted per empty float64 sequence (Fast-CDR's pessimistic 8-alignment).
TAIL_PER_EMPTY_F64 = 8

_U32 = struct.Struct("<I").unpack_from
_TIME = struct.Struct("<iI").unpack_from
_HEAD = struct.Struct("<iII").unpack_from  # stamp and the frame_id length
_CDR_LE = b"\x00\x01"
_VEC3 = struct.Struct("<3d").unpack_from
_F64_1 = struct.Struct("<d").unpack_from
#: BatteryState after the header: 7 float32, 3 uint8, bool (32 bytes, no padding).
_BATTERY = struct.Struct("<7f3B?").unpack_from
#: ... followed by the usual rest: no cell voltages or temperatures (two counts 0), empty
#: location and serial number (length 1, NUL, padding, length 1, NUL): 53 bytes.
_BATTERY_USUAL = struct.Struct("<7f3B?IIIB3xIB").unpack_from
_BATTERY_USUAL_SIZE = struct.calcsize("<7f3B?IIIB3xIB")
_BATTERY_USUAL_TAIL = (0, 0, 1, 0, 1, 0)
_F64: Dict[int, Callable] = {}
_F32: Dict[int, Callable] = {}
#: Sequence lengths whose ``struct`` unpackers (and layouts) are kept.
_CACHED_COUNTS = 64

#: Python exceptions that mean "these bytes are not the layout": a decline, never an error.
MALFORMED = (struct.error, UnicodeDecodeError, IndexError, ValueError)


class Decline(Exception):
    """The bytes are not exactly the common form; read them the reference way."""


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


def _header(b: bytes) -> Tuple[int, int, int]:
    """``(sec, nanosec, offset after the frame_id)`` of a message starting with a Header."""
    if len(b) < 17 or not b.startswith(_CDR_LE):
        raise Decline("not CDR_LE or too short")
    sec, nsec, n = _HEAD(b, 4)
    if n == 1 and b[16] == 0:  # the usual empty frame_id
        return sec, nsec, 17
    return (sec, nsec) + (_string(b, 12)[1],)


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
    return ((p + 3) & -8) + 4  # 8-aligned relative to the encapsulation header


def _layout(p: int, counts: Tuple[int, ...]):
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
            q = _at8(p)
            fmt += "x" * (q - p) + f"{count}d"
            p = q + 8 * count
        slices.append(slice(idx, idx + count))
        idx += count
    return (p, struct.Struct(fmt).unpack_from, tuple(counts)) + tuple(slices)


class Reader:
    """Field tuples of the contract's message types from CDR bytes (see module doc).

    Each method takes ``bytes`` and returns the fields in the layout of
    :func:`ibev_msgs_py.validate.values`, or raises :class:`Decline` (or one of
    :data:`MALFORMED` for bytes that do not even hold the fixed fields).

    A ``JointState`` stream keeps the same names and sequence lengths every step, so
    :meth:`joint_state` keeps the bytes of the last names block and the names read from
    them, and one ``struct`` layout for the three float64 sequences after them; the same
    names tuple object is returned while those bytes stay the same. One instance per
    stream (topic) therefore; not thread-safe.
    """

    def __init__(self) -> None:
        self._js: Optional[List[Any]] = None

    @staticmethod
    def clock(b: bytes) -> Tuple[int, int]:
        """``rosgraph_msgs/Clock``: ``(sec, nanosec)``."""
        if len(b) < 12 or not b.startswith(_CDR_LE):
            raise Decline("not CDR_LE or too short")
        _end(b, 12)
        return _TIME(b, 4)

    @staticmethod
    def vector3_stamped(b: bytes) -> Tuple[int, int, float, float, float]:
        """``geometry_msgs/Vector3Stamped``: ``(sec, nanosec, x, y, z)``."""
        sec, nsec, p = _header(b)
        p = _at8(p)
        _end(b, p + 24)
        x, y, z = _VEC3(b, p)
        return sec, nsec, x, y, z

    @staticmethod
    def twist_stamped(b: bytes) -> Tuple[int, int, float]:
        """``geometry_msgs/TwistStamped``: ``(sec, nanosec, twist.linear.x)`` (the rest
        of the twist is checked to be there; any 8 bytes are a float64)."""
        sec, nsec, p = _header(b)
        p = _at8(p)
        _end(b, p + 48)
        return sec, nsec, _F64_1(b, p)[0]

    @staticmethod
    def battery_state(b: bytes) -> Tuple[int, int, float, float, float, float, float]:
        """``sensor_msgs/BatteryState``: ``(sec, nanosec, voltage, temperature, current,
        charge, percentage)`` (float32 widened to float)."""
        sec, nsec, p = _header(b)
        p = (p + 3) & -4
        if len(b) - p >= _BATTERY_USUAL_SIZE:
            f = _BATTERY_USUAL(b, p)
            if f[11:] == _BATTERY_USUAL_TAIL:  # no cells, empty location and serial number
                _end(b, p + _BATTERY_USUAL_SIZE)
                return sec, nsec, f[0], f[1], f[2], f[3], f[6]
        f = _BATTERY(b, p)
        p += 32
        p = _f32s(b, p)[1]  # cell_voltage
        p = _f32s(b, p)[1]  # cell_temperature
        p = _string(b, (p + 3) & -4)[1]  # location
        p = _string(b, (p + 3) & -4)[1]  # serial_number
        _end(b, p)
        return sec, nsec, f[0], f[1], f[2], f[3], f[6]

    def joint_state(self, b: bytes) -> Tuple[Any, ...]:
        """``sensor_msgs/JointState``: ``(sec, nanosec, name, position, velocity, effort)``,
        sequences as tuples."""
        sec, nsec, p = _header(b)
        c = self._js
        if c is not None and c[0] == p and b.startswith(c[1], p):
            names, p, layout = c[2], c[3], c[4]
            size = len(b)
            if layout is not None and size >= layout[0]:
                need, unpack, counts, sl_pos, sl_vel, sl_eff = layout
                v = unpack(b, p)
                if (v[sl_pos.start - 1], v[sl_vel.start - 1], v[sl_eff.start - 1]) == counts:
                    pos, vel, eff = v[sl_pos], v[sl_vel], v[sl_eff]
                    if size - need > MAX_TRAILING:
                        _js_end(b, need, pos, vel, eff)
                    return sec, nsec, names, pos, vel, eff
        else:
            names, end = _names(b, p)
            c = self._js = [p, b[p:end], names, end, None]
            p = end
        size = len(b)
        start = p
        out = []
        for _ in range(3):  # position, velocity, effort
            p = (p + 3) & -4
            count = _U32(b, p)[0]
            p += 4
            if count:
                p = _at8(p)
                if p + 8 * count > size:
                    raise Decline(f"float64 count {count} does not fit")
                out.append((_F64.get(count) or _unpacker(_F64, "d", count))(b, p))
                p += 8 * count
            else:
                out.append(())
        pos, vel, eff = out
        _js_end(b, p, pos, vel, eff)
        if sum(map(len, out)) <= _CACHED_COUNTS:
            c[4] = _layout(start, tuple(map(len, out)))
        return sec, nsec, names, pos, vel, eff

    def read(self, raw, msgtype: str) -> Tuple[Any, ...]:
        """The fields of ``raw`` as a message of ``msgtype`` (one of :data:`MSGTYPES`).

        Raises
        ------
        Decline
            Not exactly in the common form (any of :data:`MALFORMED` becomes one here).
        KeyError
            ``msgtype`` is not one of :data:`MSGTYPES`.
        """
        method = getattr(self, MSGTYPES[msgtype])
        try:
            return method(raw if type(raw) is bytes else bytes(raw))
        except MALFORMED as exc:
            raise Decline(str(exc)) from None


#: The message types :class:`Reader` reads, with the name of its method.
MSGTYPES: Dict[str, str] = {
    "rosgraph_msgs/msg/Clock": "clock",
    "sensor_msgs/msg/JointState": "joint_state",
    "geometry_msgs/msg/Vector3Stamped": "vector3_stamped",
    "geometry_msgs/msg/TwistStamped": "twist_stamped",
    "sensor_msgs/msg/BatteryState": "battery_state",
}
