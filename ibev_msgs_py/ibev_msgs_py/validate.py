"""Validation of incoming contract messages (pure: no rclpy).

Every subscriber of a loop topic (the profile, plant, estimator and controller nodes, the
energy monitor and ``ibev-analyse``) checks each message by the rules here before it
touches any state: :func:`values` checks the fields of a message (one rule per topic, one
table of limits), :func:`decode` applies it to a message object, and
:class:`ibev_msgs_py.wire.WireDecoder` to the received bytes; so a message is good or bad
alike for every subscriber. :class:`InputGuard` checks the stamp against what a node has
already received and consumed, counts every rejection per topic and reason, and logs one
warning per burst. A rejected message changes nothing in the node.

Reasons (:data:`REJECT_REASONS`, the monitor's vocabulary)
----------------------------------------------------------
``nonfinite``     a NaN or inf in a used field (NaN = "not measured" is allowed where the
                  contract says so: joint positions and efforts, the other joints' speeds);
``range``         a value outside its plausibility bound (:data:`LIMITS`), or a duty outside
                  the node's ``[u_min, u_max]``, or a stamp whose ``nanosec`` is >= 1e9;
``length``        arrays whose lengths disagree with ``name``;
``unknown_joint`` a joint name the contract does not define, a name given twice, or a
                  joint / label the node needs that is missing;
``off_grid``      a stamp further than ``tolerance_ns`` (a quarter period, the monitor's
                  rule; 0 for the lock-step nodes in ``sim`` mode, whose stamps are exact)
                  from the step grid;
``stale``         a stamp before the origin, or a step at or before what this node has
                  already consumed that it never received on that topic (a late message);
``duplicate``     a step already received on that topic (also a copy of a consumed step),
                  or a second ``reference/end``;
``out_of_order``  a step this node cannot be sent now: older than the newest received on
                  that topic but never received (a hole), or, in lock-step (``sim``) mode,
                  beyond the one step the protocol can deliver next (``horizon_k``): taken,
                  it would displace the genuine message of that step.

Unlike the monitor, which forgets a step once it finalised it (so a copy of an old step is
``stale`` there), a node remembers every step it received on a topic as a few ranges, so
an exact repeat is always a ``duplicate``.
"""

from __future__ import annotations

import bisect
import math
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ibev_msgs_py import contract, convert

#: Joint names the contract defines for ``plant/joint_states``.
KNOWN_JOINTS = ("motor", "wheel", "final_drive")

#: Plausibility bounds (absolute values unless a (lo, hi) pair): the one table of the
#: project (``ibev_energy.monitor.monitor_core`` imports it). Assumed: about ten times what the reconstructed 72 V vehicle can reach (150 km/h,
#: 3000 rpm at 60 km/h, a few hundred amperes), so only corrupted values trip them.
LIMITS: Dict[str, Tuple[float, float]] = {
    "speed_mps": (-150.0, 150.0),
    "omega_radps": (-1.0e4, 1.0e4),
    "angle_rad": (-1.0e12, 1.0e12),
    "torque_nm": (-1.0e4, 1.0e4),
    "current_a": (-1.0e4, 1.0e4),
    "voltage_v": (-2.0e3, 2.0e3),
    "soc_frac": (-0.05, 1.05),
    "duty": (-1.0 - 1e-9, 1.0 + 1e-9),
    "grade_frac": (-1.0, 1.0),
    "charge_ah": (-1.0e6, 1.0e6),
    "temp_c": (-100.0, 300.0),
    "labelled": (-1.0e15, 1.0e15),
}

REJECT_REASONS = ("nonfinite", "range", "length", "unknown_joint", "off_grid", "stale",
                  "duplicate", "out_of_order")

#: Value keys of the motor joint's output y by ``JointState`` field.
OUTPUT_KEYS = {"velocity": "motor_omega_radps", "effort": "motor_torque_nm"}


class Rejected(ValueError):
    """A message that failed validation; ``reason`` is one of :data:`REJECT_REASONS`.

    ``stamp_ns`` is the rejected message's stamp when its values were checked
    (:func:`values`; a node answers a step even with an invalid command), else None.
    """

    def __init__(self, reason: str, detail: str):
        if reason not in REJECT_REASONS:
            raise ValueError(f"reason {reason!r} is not accepted; accepted: "
                             f"{', '.join(REJECT_REASONS)}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        self.stamp_ns: Optional[int] = None


# --------------------------------------------------------------------------- values
def check_value(value: Any, kind: str, name: str, allow_nan: bool = False) -> float:
    """``float(value)`` if finite (or NaN with ``allow_nan``) and within ``LIMITS[kind]``."""
    v = float(value)
    if math.isnan(v):
        if allow_nan:
            return v
        raise Rejected("nonfinite", f"{name} is NaN")
    if math.isinf(v):
        raise Rejected("nonfinite", f"{name} is {v}")
    lo, hi = LIMITS[kind]
    if not (lo <= v <= hi):
        raise Rejected("range", f"{name} = {v!r} outside [{lo}, {hi}]")
    return v


# --------------------------------------------------------------------------- the rules
# Every rule takes the message's fields (the layouts of :func:`values`), so rclpy, rosbags
# and CDR bytes (:mod:`ibev_msgs_py.wire`) are checked by the same code. The common case
# is one comparison per value (this runs for every message of every subscriber); a value
# outside it goes through check_value, which gives the reason (or lets a NaN pass where
# the contract allows it). A rejection carries the message's stamp: a node answers the
# step of a rejected command.
_NS = convert.NS_PER_S
_MOTOR = convert.MOTOR_JOINT
_LIM = {k: (float(lo), float(hi)) for k, (lo, hi) in LIMITS.items()}
_ANGLE_LO, _ANGLE_HI = _LIM["angle_rad"]
_OMEGA_LO, _OMEGA_HI = _LIM["omega_radps"]
_TORQUE_LO, _TORQUE_HI = _LIM["torque_nm"]
_CURRENT_LO, _CURRENT_HI = _LIM["current_a"]
_VOLTAGE_LO, _VOLTAGE_HI = _LIM["voltage_v"]
_SOC_LO, _SOC_HI = _LIM["soc_frac"]
_TEMP_LO, _TEMP_HI = _LIM["temp_c"]
_CHARGE_LO, _CHARGE_HI = _LIM["charge_ah"]
_DUTY_LO, _DUTY_HI = _LIM["duty"]
_SPEED_LO, _SPEED_HI = _LIM["speed_mps"]
_GRADE_LO, _GRADE_HI = _LIM["grade_frac"]
_LABEL_LO, _LABEL_HI = _LIM["labelled"]
#: What the joint-states rule derives from a names tuple (bounded: streams keep theirs).
_NAMES_CACHE_SIZE = 64
_JOINT_KEYS: Dict[Tuple[str, ...], Tuple[Tuple[str, str, str, str, bool], ...]] = {}


def _bad_nanosec(topic: str, nanosec: int) -> Rejected:
    return Rejected("range", f"{topic}: stamp nanosec = {nanosec}, accepted 0 .. {_NS - 1}")


def _unique(names: Tuple[str, ...], topic: str) -> None:
    if len(set(names)) != len(names):
        seen = set()
        for n in names:
            if n in seen:
                raise Rejected("unknown_joint", f"{topic}: name {n!r} appears twice")
            seen.add(n)


_last_joint_keys: List[Any] = [None, None]  # names tuple, its keys


def _joint_keys(names: Tuple[str, ...], topic: str):
    """``(name, angle key, omega key, torque key, NaN speed allowed)`` per joint."""
    last = _last_joint_keys
    if names is last[0]:  # a reader hands out the same tuple while the names stay
        return last[1]
    keys = _JOINT_KEYS.get(names)
    if keys is None:
        for n in names:
            if n not in KNOWN_JOINTS:
                raise Rejected("unknown_joint",
                               f"{topic}: joint {n!r}; known: {', '.join(KNOWN_JOINTS)}")
        if len(_JOINT_KEYS) >= _NAMES_CACHE_SIZE:
            _JOINT_KEYS.clear()
        keys = _JOINT_KEYS[names] = tuple(
            (n, f"{n}_angle_rad", f"{n}_omega_radps", f"{n}_torque_nm", n != _MOTOR)
            for n in names)
    last[0], last[1] = names, keys
    return keys


def _joint_field(topic: str, label: str, arr: Tuple[float, ...], n_j: int):
    """A ``JointState`` field of the wrong length: NaN (not measured) if empty."""
    if arr:
        raise Rejected("length", f"{topic}: joint_states {label} has {len(arr)} entries for "
                       f"{n_j} joints")
    return (math.nan,) * n_j


def _rule(check: Callable[[str, Tuple[Any, ...], bool], Dict[str, float]]):
    """A topic's rule ``(topic, fields, strict) -> (stamp_ns, values)`` from its value check.

    Every field tuple starts with ``(sec, nanosec)``: the stamp, the strict nanosecond check
    and the stamp carried by a rejection are written here once.
    """
    def rule(topic: str, f: Tuple[Any, ...], strict: bool) -> Tuple[int, Dict[str, float]]:
        nsec = f[1]
        stamp = f[0] * _NS + nsec
        try:
            if strict and not 0 <= nsec < _NS:
                raise _bad_nanosec(topic, nsec)
            return stamp, check(topic, f, strict)
        except Rejected as rej:
            rej.stamp_ns = stamp
            raise
    rule.__name__ = rule.__qualname__ = check.__name__
    return rule


@_rule
def _stamp_only(topic: str, f: Tuple[Any, ...], strict: bool):
    return {}


@_rule
def _joint_states(topic: str, f: Tuple[Any, ...], strict: bool):
    # the layout of convert.joint_states_from_msg (an empty field = not measured, NaN)
    _, _, names, pos, vel, eff = f
    last = _last_joint_keys  # _joint_keys' first test, inline (every step)
    keys = last[1] if names is last[0] else _joint_keys(names, topic)
    if strict:
        _unique(names, topic)
    n_j = len(names)
    if len(pos) != n_j:
        pos = _joint_field(topic, "position", pos, n_j)
    if len(vel) != n_j:
        vel = _joint_field(topic, "velocity", vel, n_j)
    if len(eff) != n_j:
        eff = _joint_field(topic, "effort", eff, n_j)
    vals: Dict[str, float] = {}
    for (n, ka, ko, kt, nan_ok), a, o, t in zip(keys, pos, vel, eff):
        # NaN = not measured (contract); only the motor velocity (the output y) is required
        if not _ANGLE_LO <= a <= _ANGLE_HI:
            a = check_value(a, "angle_rad", f"{n}.position", True)
        if not _OMEGA_LO <= o <= _OMEGA_HI:
            o = check_value(o, "omega_radps", f"{n}.velocity", allow_nan=nan_ok)
        if not _TORQUE_LO <= t <= _TORQUE_HI:
            t = check_value(t, "torque_nm", f"{n}.effort", True)
        vals[ka] = a
        vals[ko] = o
        vals[kt] = t
    return vals


@_rule
def _labelled(topic: str, f: Tuple[Any, ...], strict: bool):
    # the layout of convert.labelled_from_msg, read without numpy (this runs every step)
    _, _, names, values, variances, _ = f
    if len(values) != len(names):
        raise Rejected("length", f"{topic}: labelled vector has {len(names)} names but "
                       f"{len(values)} positions")
    if variances and len(variances) != len(names):
        raise Rejected("length", f"{topic}: labelled vector has {len(names)} names but "
                       f"{len(variances)} variances")
    if strict:
        _unique(names, topic)
    lo, hi = _LABEL_LO, _LABEL_HI
    if values:
        s = sum(values)  # finite only if every value is: then min and max decide
        if not (s - s == 0.0 and lo <= min(values) and max(values) <= hi):
            # the paper forms J* of plant/energy are NaN where undefined (J4 of the simple
            # models)
            nan_ok = "J" if topic == contract.PLANT_ENERGY else None
            for n, p in zip(names, values):
                if not lo <= p <= hi and not (p != p and nan_ok and n.startswith(nan_ok)):
                    check_value(p, "labelled", f"{topic}[{n}]")  # raises: the reason
    if variances:
        s = sum(variances)
        if not (s - s == 0.0 and lo <= min(variances) and max(variances) <= hi):
            for n, v in zip(names, variances):
                check_value(v, "labelled", f"{topic} variance[{n}]")
    return dict(zip(names, values))


@_rule
def _battery(topic: str, f: Tuple[Any, ...], strict: bool):
    _, _, voltage, temp, current, charge, soc = f
    i_b = -current  # the ROS sign flipped to the paper sign (convert.battery_from_msg)
    if not _VOLTAGE_LO <= voltage <= _VOLTAGE_HI:
        check_value(voltage, "voltage_v", "voltage")
    if not _CURRENT_LO <= i_b <= _CURRENT_HI:
        check_value(i_b, "current_a", "current")
    if not _SOC_LO <= soc <= _SOC_HI:
        check_value(soc, "soc_frac", "percentage")
    if not _TEMP_LO <= temp <= _TEMP_HI:
        temp = check_value(temp, "temp_c", "temperature", allow_nan=True)
    if not _CHARGE_LO <= charge <= _CHARGE_HI:
        charge = check_value(charge, "charge_ah", "charge", allow_nan=True)
    return {"v_b_v": voltage, "i_b_a": i_b, "soc_frac": soc, "temp_c": temp,
            "charge_ah": charge}


@_rule
def _motor(topic: str, f: Tuple[Any, ...], strict: bool):
    _, _, i_m, v_m, v_b = f
    if not (_CURRENT_LO <= i_m <= _CURRENT_HI and _VOLTAGE_LO <= v_m <= _VOLTAGE_HI
            and _VOLTAGE_LO <= v_b <= _VOLTAGE_HI):
        check_value(i_m, "current_a", "vector.x (i_m)")
        check_value(v_m, "voltage_v", "vector.y (V_m)")
        check_value(v_b, "voltage_v", "vector.z (V_b)")
    return {"i_m_a": i_m, "v_m_v": v_m, "v_b_v": v_b}


@_rule
def _command(topic: str, f: Tuple[Any, ...], strict: bool):
    _, _, u_c, u_unsat, x_i = f
    if not (_DUTY_LO <= u_c <= _DUTY_HI and _LABEL_LO <= u_unsat <= _LABEL_HI
            and _LABEL_LO <= x_i <= _LABEL_HI):
        check_value(u_c, "duty", "vector.x (u_c)")
        check_value(u_unsat, "labelled", "vector.y (unsaturated)")
        check_value(x_i, "labelled", "vector.z (integrator)")
    return {"u_c": u_c, "u_unsat": u_unsat, "x_i": x_i}


@_rule
def _grade(topic: str, f: Tuple[Any, ...], strict: bool):
    g = f[2]
    if not _GRADE_LO <= g <= _GRADE_HI:
        check_value(g, "grade_frac", "vector.x (grade)")
    return {"grade_frac": g}


@_rule
def _speed(topic: str, f: Tuple[Any, ...], strict: bool):
    _, _, v = f
    if not _SPEED_LO <= v <= _SPEED_HI:
        check_value(v, "speed_mps", "twist.linear.x")
    return {"speed_mps": v}


#: topic -> rule(topic, fields, strict) -> (stamp_ns, values)
_RULES: Dict[str, Callable[[str, Tuple[Any, ...], bool], Tuple[int, Dict[str, float]]]] = {
    contract.CLOCK: _stamp_only,
    contract.PROFILE_END: _stamp_only,
    contract.PLANT_START: _stamp_only,
    contract.JOINT_STATES: _joint_states,
    contract.BATTERY: _battery,
    contract.MOTOR: _motor,
    contract.VEHICLE_SPEED: _speed,
    contract.SPEED_REFERENCE: _speed,
    contract.GRADE_REFERENCE: _grade,
    contract.COMMAND: _command,
    contract.PLANT_ENERGY: _labelled,
    contract.PLANT_STATE: _labelled,
    contract.ESTIMATE: _labelled,
}


def _unknown(topic: str) -> KeyError:
    return KeyError(f"decode: topic {topic!r} is not a contract input topic")


def values(topic: str, fields: Tuple[Any, ...], strict: bool = True
           ) -> Tuple[int, Dict[str, float]]:
    """Check the fields of one contract message; ``(stamp_ns, values)`` as :func:`decode`.

    ``fields`` by topic (what :class:`ibev_msgs_py.cdr.Reader` reads, and
    what :func:`decode` takes from a message object; sequences as tuples of float):

    * ``clock``, ``reference/end``, ``plant/start``: ``(sec, nanosec)``;
    * ``plant/joint_states`` and the labelled vectors (``plant/state``, ``plant/energy``,
      ``estimator/state``): ``(sec, nanosec, name, position, velocity, effort)``;
    * ``plant/battery``: ``(sec, nanosec, voltage, temperature, current, charge,
      percentage)`` (the ROS sign of the current);
    * the ``Vector3Stamped`` topics: ``(sec, nanosec, x, y, z)``;
    * the ``TwistStamped`` topics: ``(sec, nanosec, twist.linear.x)``.

    Raises
    ------
    Rejected
        As :func:`decode`; its ``stamp_ns`` is the message's stamp.
    KeyError
        ``topic`` is not a contract input topic.
    """
    rule = _RULES.get(topic)
    if rule is None:
        raise _unknown(topic)
    return rule(topic, fields, strict)


def rule_of(topic: str) -> Callable[[str, Tuple[Any, ...], bool], Tuple[int, Dict[str, float]]]:
    """The rule :func:`values` applies to ``topic``: ``rule(topic, fields, strict)``
    (for a caller that checks many messages of one topic, :mod:`ibev_msgs_py.wire`).

    Raises
    ------
    KeyError
        ``topic`` is not a contract input topic.
    """
    rule = _RULES.get(topic)
    if rule is None:
        raise _unknown(topic)
    return rule


def _floats(seq: Any) -> Tuple[float, ...]:
    return tuple(map(float, seq))


def _time(t: Any) -> Tuple[int, int]:
    return int(t.sec), int(t.nanosec)


def _fields_of(topic: str, msg: Any) -> Tuple[Any, ...]:
    """The fields :func:`values` checks, read by attribute from a message object (rclpy,
    rosbags or a stand-in with the same attributes).

    Raises
    ------
    KeyError
        ``topic`` is not a contract input topic.
    """
    if topic not in _RULES:
        raise _unknown(topic)
    if topic == contract.CLOCK:
        return _time(msg.clock)
    if topic in (contract.PROFILE_END, contract.PLANT_START):
        return _time(msg.stamp)
    head = _time(msg.header.stamp)
    rule = _RULES[topic]
    if rule is _joint_states or rule is _labelled:
        return head + (tuple(str(n) for n in msg.name), _floats(msg.position),
                       _floats(msg.velocity), _floats(msg.effort))
    if topic == contract.BATTERY:
        return head + (float(msg.voltage), float(msg.temperature), float(msg.current),
                       float(msg.charge), float(msg.percentage))
    if rule is _speed:
        return head + (float(msg.twist.linear.x),)
    v = msg.vector
    return head + (float(v.x), float(v.y), float(v.z))


def decode(topic: str, msg: Any, strict: bool = True) -> Tuple[int, Dict[str, float]]:
    """Check one contract message's values and return ``(stamp_ns, values)``.

    The one decoder of the project: :func:`values` of the message's fields. The loop
    nodes and the energy monitor (``strict=False``, live and on a bag) read the bytes they
    receive through :class:`ibev_msgs_py.wire.WireDecoder`, which applies the same rules
    and comes here (through rclpy or rosbags) only for bytes it declines. Stamps are *not*
    checked against the step grid or the node's history here: that is
    :meth:`InputGuard.step` (the monitor has its own step alignment).

    Parameters
    ----------
    topic : str
        Contract (relative) topic name, e.g. ``"control/command"``.
    msg : message object
        Of the contract type of ``topic``.
    strict : bool
        True (the nodes): also reject a name given twice in a ``JointState``
        (``unknown_joint``) and a stamp with ``nanosec >= 1e9`` (``range``). False (the
        monitor's rules): accept both (the later of two equal names wins; the stamp is
        ``sec * 1e9 + nanosec``).

    Returns
    -------
    stamp_ns : int
        Header stamp (``clock`` for ``clock``) in nanoseconds (may be negative).
    values : dict[str, float]
        ``u_c``, ``u_unsat``, ``x_i`` (command); ``speed_mps``; ``grade_frac``;
        ``<joint>_angle_rad`` / ``_omega_radps`` / ``_torque_nm`` (joint states);
        ``i_m_a``, ``v_m_v``, ``v_b_v`` (motor); battery fields; labels for labelled
        vectors (in message order); empty for ``clock`` and ``reference/end``.

    Raises
    ------
    Rejected
        ``nonfinite``, ``range``, ``length`` or ``unknown_joint``.
    KeyError
        ``topic`` is not a contract input topic.
    """
    return values(topic, _fields_of(topic, msg), strict)


def stamp_of(topic: str, msg: Any) -> Optional[int]:
    """The stamp of ``msg`` in ns without any value check (None if it cannot be read)."""
    try:
        t = msg.clock if topic == contract.CLOCK else (
            msg.stamp if topic in (contract.PROFILE_END, contract.PLANT_START)
            else msg.header.stamp)
        return convert.time_to_ns(t)
    except (AttributeError, TypeError, ValueError):
        return None


def applied_duty_of(values: Mapping[str, float], k_c: float) -> float:
    """The duty a decoded ``plant/motor`` sample says the drive applied (``V_m / (K_c V_b)``,
    :func:`ibev_msgs_py.drive.applied_duty`).

    Raises
    ------
    Rejected
        ``range`` when the battery voltage gives no duty (V_b <= 0).
    """
    from ibev_msgs_py.drive import applied_duty

    u_a = applied_duty(values["v_m_v"], values["v_b_v"], k_c)
    if not math.isfinite(u_a):
        raise Rejected("range", f"{contract.MOTOR}: vector.z (V_b) {values['v_b_v']} V gives "
                       "no applied duty V_m / (K_c V_b); accepted: V_b > 0")
    return u_a


def warm_up_applied_duty(k_c: float) -> None:
    """Decode one plausible ``plant/motor`` sample with :func:`applied_duty_of`: a process's
    first call loads its compiled kernel (4.7-5.7 ms, measured in a realtime callback)."""
    applied_duty_of({"v_m_v": 10.0, "v_b_v": 300.0}, k_c)


def motor_output(values: Mapping[str, float], field: str,
                 topic: str = contract.JOINT_STATES) -> float:
    """The measured output y: the motor joint's ``velocity`` or ``effort`` (finite).

    Raises
    ------
    Rejected
        ``unknown_joint`` without a motor joint, ``nonfinite`` if y is NaN.
    """
    try:
        key = OUTPUT_KEYS[field]
    except KeyError:
        raise ValueError(f"field: {field!r} is not accepted; accepted: "
                         f"{', '.join(OUTPUT_KEYS)}") from None
    if key not in values:
        raise Rejected("unknown_joint", f"{topic}: no {convert.MOTOR_JOINT!r} joint (it holds "
                       f"the measured output y)")
    y = values[key]
    if not math.isfinite(y):
        raise Rejected("nonfinite", f"{topic}: {convert.MOTOR_JOINT}.{field} (y) is {y}")
    return y


def select_labels(values: Mapping[str, float], labels: Sequence[str], topic: str) -> np.ndarray:
    """The values of ``labels`` in that order (float64, bit-exact).

    Raises
    ------
    Rejected
        ``unknown_joint`` naming the labels that are missing.
    """
    missing = [n for n in labels if n not in values]
    if missing:
        raise Rejected("unknown_joint", f"{topic}: labels {missing} missing; it holds: "
                       f"{', '.join(values) or 'none'}")
    return np.array([values[n] for n in labels], dtype=np.float64)


def check_duty(u: float, u_min: float, u_max: float) -> float:
    """``u`` if within the node's ``[u_min, u_max]``, else ``Rejected("range")``."""
    if not (u_min <= u <= u_max):
        raise Rejected("range", f"{contract.COMMAND}: u_c = {u!r} outside [{u_min}, {u_max}] "
                       "(u_min, u_max)")
    return u


# --------------------------------------------------------------------------- stamps
class BurstThrottle:
    """One warning per burst of rejections (the loop nodes' and the energy monitor's).

    A burst starts with a rejection after at least ``quiet_s`` without one; only its first
    rejection is reported (:meth:`hit` returns True). Pure: the caller passes the time.
    """

    def __init__(self, quiet_s: float = 2.0):
        if not (quiet_s > 0.0):
            raise ValueError(f"quiet_s must be > 0, got {quiet_s!r}")
        self.quiet_s = float(quiet_s)
        self._last_s: Optional[float] = None
        self.suppressed = 0

    def hit(self, now_s: float) -> bool:
        """Record one rejection at ``now_s``; True if it opens a new burst."""
        new = self._last_s is None or (now_s - self._last_s) >= self.quiet_s
        self._last_s = now_s
        if new:
            self.suppressed = 0
        else:
            self.suppressed += 1
        return new


class _Steps:
    """The set of steps received on one topic, as sorted disjoint ranges ``[lo, hi]``.

    A gapless stream is one range. At most ``max_ranges`` are kept (the oldest are
    forgotten), so memory stays bounded on a stream with many holes.
    """

    __slots__ = ("lo", "hi", "max_ranges")

    def __init__(self, max_ranges: int):
        self.lo: List[int] = []
        self.hi: List[int] = []
        self.max_ranges = max_ranges

    def __contains__(self, k: int) -> bool:
        i = bisect.bisect_right(self.lo, k) - 1
        return i >= 0 and k <= self.hi[i]

    @property
    def newest(self) -> Optional[int]:
        return self.hi[-1] if self.hi else None

    def add(self, k: int) -> None:
        if self.hi and k == self.hi[-1] + 1:  # the usual case: the next step
            self.hi[-1] = k
            return
        i = bisect.bisect_right(self.lo, k) - 1
        if i >= 0 and k <= self.hi[i]:
            return
        left = i >= 0 and self.hi[i] == k - 1
        right = i + 1 < len(self.lo) and self.lo[i + 1] == k + 1
        if left and right:
            self.hi[i] = self.hi.pop(i + 1)
            self.lo.pop(i + 1)
        elif left:
            self.hi[i] = k
        elif right:
            self.lo[i + 1] = k
        else:
            self.lo.insert(i + 1, k)
            self.hi.insert(i + 1, k)
            if len(self.lo) > self.max_ranges:
                del self.lo[0], self.hi[0]


def step_on_grid(topic: str, stamp_ns: int, origin_ns: int, dt_ns: int,
                 tolerance_ns: int) -> int:
    """Step of ``stamp_ns`` on ``t_k = origin_ns + k dt_ns`` (:func:`contract.nearest_step`),
    the one stamp-to-step rule of every node and the monitor.

    Raises
    ------
    Rejected
        ``stale`` before the origin, ``off_grid`` further than ``tolerance_ns`` from a step.
    """
    if int(stamp_ns) < origin_ns:
        raise Rejected("stale", f"{topic}: stamp {stamp_ns} ns is before the origin "
                       f"{origin_ns} ns")
    k, off = contract.nearest_step(stamp_ns, dt_ns, origin_ns)
    if abs(off) > tolerance_ns:
        raise Rejected("off_grid", f"{topic}: stamp {stamp_ns} ns is {off} ns off the {dt_ns} "
                       "ns step grid")
    return k


class InputGuard:
    """Stamp checks, rejection counters and the burst throttle of one node's inputs.

    Parameters
    ----------
    dt_ns : int
        Control period (ns): the step grid is ``origin_ns + k * dt_ns``.
    origin_ns : int or None
        Stamp of step 0: ``0`` in ``sim`` mode; ``None`` = the first accepted stamp (a real
        vehicle stamps with its own clock).
    quiet_s : float
        A rejection after this long without one opens a new burst (one warning per burst).
    log : callable(str), optional
        Where the one warning of a burst goes (a node passes its logger's ``warning``;
        tests may wrap it to count lines).
    now_s : callable() -> float
        Time source of the throttle (default ``time.monotonic``; tests may inject one).
    max_ranges : int
        Ranges of received steps remembered per topic (see :class:`_Steps`).
    tolerance_ns : int, optional
        Accepted distance of a stamp from the grid: default a quarter period (the monitor's
        rule, for a jittering driver clock); 0 in lock-step, where stamps are exactly
        ``k * dt_ns`` and a node keys its buffers by stamp.
    """

    def __init__(self, dt_ns: int, origin_ns: Optional[int] = 0, quiet_s: float = 2.0,
                 log: Optional[Callable[[str], None]] = None,
                 now_s: Callable[[], float] = time.monotonic, max_ranges: int = 64,
                 tolerance_ns: Optional[int] = None):
        if int(dt_ns) <= 0:
            raise ValueError(f"dt_ns must be > 0, got {dt_ns}")
        if int(max_ranges) < 1:
            raise ValueError(f"max_ranges must be >= 1, got {max_ranges}")
        tol = int(dt_ns) // 4 if tolerance_ns is None else int(tolerance_ns)
        if not 0 <= tol <= int(dt_ns) // 4:
            raise ValueError(f"tolerance_ns must be in [0, {int(dt_ns) // 4}] (a quarter "
                             f"period), got {tolerance_ns}")
        self.tolerance_ns = tol
        self.dt_ns = int(dt_ns)
        self.origin_ns: Optional[int] = None if origin_ns is None else int(origin_ns)
        self.throttle = BurstThrottle(quiet_s)
        self.log = log
        self.now_s = now_s
        self.max_ranges = int(max_ranges)
        self.rejected: Dict[str, Dict[str, int]] = {}
        #: accepted messages dropped unused from a bounded buffer, per topic (:meth:`bound`)
        self.dropped: Dict[str, int] = {}
        self._drop_throttle = BurstThrottle(quiet_s)
        self._seen: Dict[str, _Steps] = {}
        self._once: Dict[str, int] = {}

    # ------------------------------------------------------------------ stamps
    def _grid(self, topic: str, stamp_ns: int, origin_ns: int) -> int:
        return step_on_grid(topic, stamp_ns, origin_ns, self.dt_ns, self.tolerance_ns)

    def step_of(self, topic: str, stamp_ns: int) -> int:
        """Step of ``stamp_ns`` on the grid, without recording it (``stale`` / ``off_grid``)."""
        origin = self.origin_ns if self.origin_ns is not None else int(stamp_ns)
        return self._grid(topic, stamp_ns, origin)

    def newest(self, topic: str) -> Optional[int]:
        """Newest step received on ``topic`` (None before the first)."""
        s = self._seen.get(topic)
        return None if s is None else s.newest

    def step(self, topic: str, stamp_ns: int, consumed_k: int = -1,
             horizon_k: Optional[int] = None) -> int:
        """Check ``stamp_ns`` of a message on ``topic``; record and return its step.

        Parameters
        ----------
        topic : str
        stamp_ns : int
        consumed_k : int
            Newest step of this topic the node has already used; an unseen step at or
            before it is ``stale`` (a late message).
        horizon_k : int, optional
            Lock-step: the newest step that can legitimately arrive now; a later one is
            ``out_of_order``. None (realtime): no bound.

        Returns
        -------
        int
            The step index ``k`` (recorded as received on ``topic``).

        Raises
        ------
        Rejected
            ``stale``, ``off_grid``, ``duplicate`` or ``out_of_order`` (nothing recorded).
        """
        origin = self.origin_ns if self.origin_ns is not None else int(stamp_ns)
        k = self._grid(topic, stamp_ns, origin)
        seen = self._seen.get(topic)
        if seen is not None and k in seen:
            raise Rejected("duplicate", f"{topic}: step {k} already received")
        if k <= consumed_k:
            raise Rejected("stale", f"{topic}: step {k} arrived after this node consumed "
                           f"step {consumed_k}")
        if horizon_k is not None and k > horizon_k:
            raise Rejected("out_of_order", f"{topic}: step {k} is ahead of step {horizon_k}, "
                           "the latest the lock-step protocol can deliver now")
        if seen is not None and seen.newest is not None and k < seen.newest:
            raise Rejected("out_of_order", f"{topic}: step {k} (never received) after step "
                           f"{seen.newest}")
        if seen is None:
            seen = self._seen[topic] = _Steps(self.max_ranges)
        seen.add(k)
        self.origin_ns = origin
        return k

    def take_duty(self, values: Mapping[str, float], u_min: float, u_max: float
                  ) -> Optional[float]:
        """The duty ``u_c`` of a decoded ``control/command`` if within ``[u_min, u_max]``;
        None when it is not (then counted and warned here, once). The caller still checks
        the stamp against its lock-step position (an invalid command answers its step)."""
        try:
            return check_duty(values["u_c"], u_min, u_max)
        except Rejected as rej:
            self.reject(contract.COMMAND, rej)
            return None

    def take_end(self, msg: Any) -> Optional[int]:
        """Decode and check a ``reference/end`` message; its stamp (ns), or None when it is
        rejected (then counted and warned like any other input)."""
        try:
            stamp, _ = decode(contract.PROFILE_END, msg)
            return self.once(contract.PROFILE_END, stamp)
        except Rejected as rej:
            self.reject(contract.PROFILE_END, rej)
            return None

    def once(self, topic: str, stamp_ns: int) -> int:
        """Check a message sent once per run (``reference/end``); return its stamp.

        Before the origin is known the grid cannot be checked; the stamp is then taken
        as is (it does not fix the origin).

        Raises
        ------
        Rejected
            ``stale`` (before the origin), ``off_grid``, ``duplicate`` (a second one).
        """
        if self.origin_ns is not None:
            self._grid(topic, stamp_ns, self.origin_ns)
        if topic in self._once:
            first = self._once[topic]
            same = "the same stamp" if first == int(stamp_ns) else f"stamp {stamp_ns} ns"
            raise Rejected("duplicate", f"{topic} is sent once; already have stamp {first} ns "
                           f"(this one: {same})")
        self._once[topic] = int(stamp_ns)
        return int(stamp_ns)

    # ------------------------------------------------------------------ buffers
    def bound(self, topic: str, buffer: Dict[int, Any], newest_ns: int, keep_steps: int) -> int:
        """Drop the entries of ``buffer`` older than ``newest_ns`` by more than ``keep_steps``.

        ``buffer`` holds accepted messages of ``topic`` keyed by stamp (ns) that wait for a
        partner (a state for a reference, a command for a sample ...). When the partner
        stops coming (realtime: a dead estimator), the buffer would grow with the run;
        this keeps at most ``keep_steps + 1`` steps. Dropped entries are counted per topic
        (:attr:`dropped`, in the node's ``run/input_counts`` record) and logged once per burst.

        Stamps normally enter in increasing order (:meth:`step` rejects older ones), so
        this costs O(1) per call plus O(1) per dropped entry.

        Returns
        -------
        int
            Entries dropped by this call.
        """
        if int(keep_steps) < 0:
            raise ValueError(f"keep_steps must be >= 0, got {keep_steps}")
        if not buffer:
            return 0
        limit = int(newest_ns) - int(keep_steps) * self.dt_ns
        if next(iter(buffer)) >= limit and len(buffer) <= int(keep_steps) + 1:
            return 0  # the oldest (first) entry is recent enough: nothing to drop
        old = [stamp for stamp in buffer if stamp < limit]
        for stamp in old:
            del buffer[stamp]
        if old:
            self.dropped[topic] = self.dropped.get(topic, 0) + len(old)
            before = self._drop_throttle.suppressed
            if self._drop_throttle.hit(self.now_s()) and self.log is not None:
                extra = f" (previous burst: {before} more not logged)" if before else ""
                self.log(f"dropped {len(old)} buffered {topic} message(s) more than "
                         f"{keep_steps} steps older than stamp {int(newest_ns)} ns: what they "
                         f"wait for did not come; counted (report.json input_dropped), "
                         f"further drops of this burst are counted, not logged{extra}")
        return len(old)

    # ------------------------------------------------------------------ counting
    def reject(self, topic: str, rej: Rejected) -> bool:
        """Count ``rej`` on ``topic``; log it if it opens a burst (returns True then)."""
        per = self.rejected.setdefault(topic, {})
        per[rej.reason] = per.get(rej.reason, 0) + 1
        before = self.throttle.suppressed
        new = self.throttle.hit(self.now_s())
        if new and self.log is not None:
            extra = f" (previous burst: {before} more not logged)" if before else ""
            self.log(f"rejected {topic}: {rej}; nothing changed; counted (report.json "
                     f"input_rejections), further rejections of this burst are counted, not "
                     f"logged{extra}")
        return new

    @property
    def rejected_total(self) -> int:
        return int(sum(sum(r.values()) for r in self.rejected.values()))

    def counts(self) -> Dict[str, Dict[str, int]]:
        """``{topic: {reason: n}}``, sorted."""
        return {t: dict(sorted(r.items())) for t, r in sorted(self.rejected.items())}

    def summary(self, node: str) -> Dict[str, Any]:
        """The input-counter record of ``node`` (see :mod:`ibev_msgs_py.inputs_report`);
        with ``dropped`` (``{topic: n}``, :meth:`bound`) when a buffer dropped anything."""
        out: Dict[str, Any] = {"node": node, "rejected": self.counts(),
                               "rejected_total": self.rejected_total}
        if self.dropped:
            out["dropped"] = dict(sorted(self.dropped.items()))
        return out


def oldest_unanswered(held: Mapping[str, Mapping[int, Any]], primary: Sequence[str],
                      answered_stamp: Optional[int], end_stamp: Optional[int],
                      armed: bool = True) -> Optional[Dict[str, Any]]:
    """The oldest step a node holds an input of but has not answered, for its input record.

    Parameters
    ----------
    held : mapping topic -> {stamp_ns: value}
        What the node buffers per input topic.
    primary : sequence of str
        The topics whose presence makes a step one the node must answer (a motor sample
        alone, after the last step, is not).
    answered_stamp : int or None
        The stamp of the last step answered (None or < 0: none yet).
    end_stamp : int or None
        The run's last step, once known: a node that answered it is not waiting.
    armed : bool
        False while the node still waits for its readers and writers.

    Returns
    -------
    dict or None
        ``{"armed", "stamp_ns", "has", "waits_for"}``, or None when nothing is pending and
        the node is armed, or when it answered the run's last step.
    """
    last = -1 if answered_stamp is None else answered_stamp
    if end_stamp is not None and last >= end_stamp:
        return None
    pending = [s for t in primary for s in held[t]
               if s > last and (end_stamp is None or s <= end_stamp)]
    if not pending:
        return None if armed else {"armed": False, "stamp_ns": None, "has": [],
                                   "waits_for": sorted(held)}
    s = min(pending)
    return {"armed": bool(armed), "stamp_ns": int(s),
            "has": [t for t, d in held.items() if s in d],
            "waits_for": [t for t, d in held.items() if s not in d]}
