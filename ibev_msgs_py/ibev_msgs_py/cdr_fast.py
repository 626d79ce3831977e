"""One-pass decoding of the energy monitor's contract messages from CDR bytes (pure).

The monitor receives every loop message serialized (raw subscriptions). The reference
path decodes the bytes with the rosbags typestore (:func:`ibev_energy.monitor.bag.deserialize`)
and then checks the message with :func:`ibev_msgs_py.validate.decode` (``strict=False``,
the monitor's rules): about 14 us per message (``benchmarks/monitor_path.py``: 8.7 us
rosbags + 5.0 us feed), ten messages per step, most of the monitor's Python time; this
takes about 2 us. :class:`FastDecoder` does both in one pass with ``struct`` for the common
case and *declines* (returns None) everything else, which then goes the reference way
and gets the reference result, so no rejection and no reason changes:

* Parsing is exact or declined: encapsulation CDR_LE (``00 01``; big-endian is declined),
  XCDR1 alignment relative to the end of the 4-byte encapsulation header, every field of
  the type read (so data that rosbags cannot read is declined, not half-read), strings
  length-prefixed and NUL-terminated UTF-8, and only the padding rclpy's serializer leaves
  after the last field: Fast-CDR sizes its buffer as if every empty float64 sequence were
  8-aligned (see :func:`ibev_energy.monitor.bag.deserialize`; measured tails of a ``JointState``:
  4, 8 or 12 bytes with one to three empty sequences, never more), so up to
  :data:`TAIL_PER_EMPTY_F64` bytes per empty float64 sequence more than
  :data:`MAX_TRAILING` (rosbags' own tolerance; measured for the other types: 0); longer
  tails are declined.
* Values are accepted only where :func:`ibev_msgs_py.validate.decode` accepts them, and
  then the result is exactly its ``(stamp_ns, values)``: the same keys in the same order,
  the same floats (``struct`` reads float64 and float32 as rosbags does). A NaN, inf,
  out-of-range value (:data:`ibev_msgs_py.validate.LIMITS`, read when the decoder is
  built), inconsistent lengths or an unknown joint makes it decline.
* ``reference/end`` (once per run, its ``frame_id`` names the cycle) and any topic not in
  :data:`TYPE_OF` are always declined.

The plain parse (field tuples, :func:`ibev_msgs_py.cdr.parse`) and its byte-level rules
live in :mod:`ibev_msgs_py.cdr`; tests compare it field for field with rosbags. ``ibev_energy/test/test_cdr_fast.py`` checks both layers against the
reference on seeded random messages, NaN/inf, empty and long arrays, unicode names and the
padding case.
"""

from __future__ import annotations

import struct
from typing import Any, Callable, Dict, Optional, Tuple

from ibev_msgs_py import contract
from ibev_msgs_py.cdr import (  # the byte-level rules, shared with the loop nodes' reader
    MAX_TRAILING, _NS, _U32, _BATTERY_USUAL, _BATTERY_USUAL_SIZE, _BATTERY_USUAL_TAIL,
    _F64_1, _F64, _CACHED_COUNTS, Decline, _unpacker, _header,
    _names, _end, _js_end, _at8, _layout, _vector3,
    parse_clock, parse_battery_state,
)
from ibev_msgs_py.validate import KNOWN_JOINTS, LIMITS

#: Contract topics the decoder handles, with their types.
TYPE_OF = {t.name: t.msg_type for t in contract.loop_topics()}


# --------------------------------------------------------------------------- one pass
def _bounds(kind: str) -> Tuple[float, float]:
    lo, hi = LIMITS[kind]
    return float(lo), float(hi)


class FastDecoder:
    """Per-topic one-pass decoders ``raw -> (stamp_ns, values)`` or None (see module doc).

    Holds small per-topic caches (the names block of the last ``JointState`` and what is
    derived from it), so one instance per monitor; not thread-safe.
    """

    def __init__(self) -> None:
        self.declined: Dict[str, int] = {}
        self._cache: Dict[str, Tuple[int, bytes, Any, int]] = {}
        lim = {k: _bounds(k) for k in LIMITS}
        self._lim = lim
        labelled = self._labelled
        self._fns: Dict[str, Callable[[str, bytes], Tuple[int, Dict[str, float]]]] = {
            contract.CLOCK: self._clock,
            contract.JOINT_STATES: self._joint_states,
            contract.BATTERY: self._battery,
            contract.MOTOR: self._motor,
            contract.VEHICLE_SPEED: self._speed,
            contract.SPEED_REFERENCE: self._speed,
            contract.GRADE_REFERENCE: self._grade,
            contract.COMMAND: self._command,
            contract.PLANT_ENERGY: labelled,
            contract.PLANT_STATE: labelled,
            contract.ESTIMATE: labelled,
        }

    def handles(self, topic: str) -> bool:
        """True if :meth:`decode` can accept messages of ``topic`` at all."""
        return topic in self._fns

    def decode(self, topic: str, raw) -> Optional[Tuple[int, Dict[str, float]]]:
        """``validate.decode(topic, msg, strict=False)`` of the message in ``raw``, or None.

        None (counted in :attr:`declined`) means: not decided here, decode the reference
        way; it is returned for every message the reference decoder rejects, and for any
        bytes not exactly in the common form.
        """
        fn = self._fns.get(topic)
        if fn is not None:
            try:
                return fn(topic, raw if type(raw) is bytes else bytes(raw))
            except (Decline, struct.error, UnicodeDecodeError, IndexError, ValueError):
                pass  # the reference path decides (and raises, if it must)
        self.declined[topic] = self.declined.get(topic, 0) + 1
        return None

    # ------------------------------------------------------------------ types
    def _clock(self, topic: str, b: bytes):
        sec, nsec = parse_clock(b)
        return sec * _NS + nsec, {}

    def _js(self, topic: str, b: bytes, derive: Callable):
        """A ``JointState``: ``(stamp_ns, names, derive(names), position, velocity,
        effort)``. The names (and what is derived from them) are reparsed only when their
        bytes change, and the three float64 sequences after them are read with one
        ``struct`` layout while their counts stay those of the last message (both are the
        same every step); a count that differs is read the general way."""
        sec, nsec, _, p = _header(b)
        c = self._cache.get(topic)
        if c is not None and c[0] == p and b.startswith(c[1], p):
            names, extra, p, layout = c[2], c[3], c[4], c[5]
            size = len(b)
            if layout is not None and size >= layout[0]:
                need, unpack, counts, sl_pos, sl_vel, sl_eff = layout
                v = unpack(b, p)
                if (v[sl_pos.start - 1], v[sl_vel.start - 1], v[sl_eff.start - 1]) == counts:
                    pos, vel, eff = v[sl_pos], v[sl_vel], v[sl_eff]
                    if size - need > MAX_TRAILING:
                        _js_end(b, need, pos, vel, eff)
                    return sec * _NS + nsec, names, extra, pos, vel, eff
        else:
            names, end = _names(b, p)
            extra = derive(names)
            c = self._cache[topic] = [p, b[p:end], names, extra, end, None]
            p = end
        size = len(b)
        start = p
        out = []
        for _ in range(3):  # position, velocity, effort
            p = (p + 3) & -4
            count = _U32(b, p)[0]
            p += 4
            if count:
                p = ((p + 3) & -8) + 4  # 8-aligned relative to the encapsulation header
                if p + 8 * count > size:
                    raise Decline(f"float64 count {count} does not fit")
                out.append((_F64.get(count) or _unpacker(_F64, "d", count))(b, p))
                p += 8 * count
            else:
                out.append(())
        pos, vel, eff = out
        if size - p > MAX_TRAILING:
            _js_end(b, p, pos, vel, eff)
        if sum(map(len, out)) <= _CACHED_COUNTS:
            c[5] = _layout(start, tuple(map(len, out)))
        return sec * _NS + nsec, names, extra, pos, vel, eff

    @staticmethod
    def _no_extra(names):
        return None

    def _labelled(self, topic: str, b: bytes):
        stamp, names, _, pos, var, _ = self._js(topic, b, self._no_extra)
        n = len(names)
        if len(pos) != n or (var and len(var) != n):
            raise Decline("lengths")
        lo, hi = self._lim["labelled"]
        if pos:
            s = sum(pos)
            if not (s - s == 0.0 and min(pos) >= lo and max(pos) <= hi):
                # validate._labelled: the paper forms J* of plant/energy may be NaN
                if topic != contract.PLANT_ENERGY:
                    raise Decline("value")
                for name, v in zip(names, pos):
                    if not (lo <= v <= hi) and not (v != v and name.startswith("J")):
                        raise Decline("value")
        if var:
            s = sum(var)
            if not (s - s == 0.0 and min(var) >= lo and max(var) <= hi):
                raise Decline("variance")
        return stamp, dict(zip(names, pos))

    @staticmethod
    def _joint_keys(names):
        if any(n not in KNOWN_JOINTS for n in names):
            return None
        return tuple((f"{n}_angle_rad", f"{n}_omega_radps", f"{n}_torque_nm",
                      n != "motor") for n in names)

    def _joint_states(self, topic: str, b: bytes):
        stamp, names, keys, pos, vel, eff = self._js(topic, b, self._joint_keys)
        if keys is None:
            raise Decline("unknown joint")
        n = len(names)
        nan = float("nan")
        if len(pos) != n:
            if pos:
                raise Decline("lengths")
            pos = (nan,) * n
        if len(vel) != n:
            if vel:
                raise Decline("lengths")
            vel = (nan,) * n
        if len(eff) != n:
            if eff:
                raise Decline("lengths")
            eff = (nan,) * n
        alo, ahi = self._lim["angle_rad"]
        olo, ohi = self._lim["omega_radps"]
        tlo, thi = self._lim["torque_nm"]
        vals: Dict[str, float] = {}
        for (ka, ko, kt, nan_ok), a, o, t in zip(keys, pos, vel, eff):
            if not (alo <= a <= ahi or a != a):
                raise Decline("angle")
            if not (olo <= o <= ohi or (nan_ok and o != o)):
                raise Decline("omega")
            if not (tlo <= t <= thi or t != t):
                raise Decline("torque")
            vals[ka] = a
            vals[ko] = o
            vals[kt] = t
        return stamp, vals

    def _battery(self, topic: str, b: bytes):
        sec, nsec, _, p = _header(b)
        p = (p + 3) & -4
        f = None
        if len(b) - p >= _BATTERY_USUAL_SIZE:
            f = _BATTERY_USUAL(b, p)
            if f[11:] == _BATTERY_USUAL_TAIL:  # no cells, empty location and serial number
                _end(b, p + _BATTERY_USUAL_SIZE)
            else:
                f = None
        if f is None:
            f = parse_battery_state(b)[3:]
        voltage, temp, current, charge, soc = f[0], f[1], f[2], f[3], f[6]
        i_b = -current  # the ROS sign flipped to the paper sign (convert.battery_from_msg)
        lim = self._lim
        lo, hi = lim["voltage_v"]
        if not lo <= voltage <= hi:
            raise Decline("voltage")
        lo, hi = lim["current_a"]
        if not lo <= i_b <= hi:
            raise Decline("current")
        lo, hi = lim["soc_frac"]
        if not lo <= soc <= hi:
            raise Decline("percentage")
        lo, hi = lim["temp_c"]
        if not (lo <= temp <= hi or temp != temp):
            raise Decline("temperature")
        lo, hi = lim["charge_ah"]
        if not (lo <= charge <= hi or charge != charge):
            raise Decline("charge")
        return sec * _NS + nsec, {"v_b_v": voltage, "i_b_a": i_b, "soc_frac": soc,
                                  "temp_c": temp, "charge_ah": charge}

    def _motor(self, topic: str, b: bytes):
        sec, nsec, x, y, z = _vector3(b)
        lo, hi = self._lim["current_a"]
        vlo, vhi = self._lim["voltage_v"]
        if not (lo <= x <= hi and vlo <= y <= vhi and vlo <= z <= vhi):
            raise Decline("value")
        return sec * _NS + nsec, {"i_m_a": x, "v_m_v": y, "v_b_v": z}

    def _command(self, topic: str, b: bytes):
        sec, nsec, x, y, z = _vector3(b)
        lo, hi = self._lim["duty"]
        llo, lhi = self._lim["labelled"]
        if not (lo <= x <= hi and llo <= y <= lhi and llo <= z <= lhi):
            raise Decline("value")
        return sec * _NS + nsec, {"u_c": x, "u_unsat": y, "x_i": z}

    def _grade(self, topic: str, b: bytes):
        sec, nsec, x, _, _ = _vector3(b)
        lo, hi = self._lim["grade_frac"]
        if not lo <= x <= hi:
            raise Decline("value")
        return sec * _NS + nsec, {"grade_frac": x}

    def _speed(self, topic: str, b: bytes):
        sec, nsec, _, p = _header(b)
        p = _at8(p)
        _end(b, p + 48)  # the whole Twist is there (any 8 bytes are a float64)
        x = _F64_1(b, p)[0]
        lo, hi = self._lim["speed_mps"]
        if not lo <= x <= hi:
            raise Decline("value")
        return sec * _NS + nsec, {"speed_mps": x}
