"""Pure conversions between the contract's ROS messages and numpy / plain Python values.

No rclpy import here: the message classes are plain Python (rosidl generated) and can be
built and read without ``rclpy.init``. Every function works on the layout documented in
:mod:`ibev_msgs_py.contract`; stamps are integer nanoseconds (``contract.stamp_ns``).

Float64 everywhere a value feeds the loop arithmetic (measured output, estimate,
command, energy): ``JointState`` and ``Vector3Stamped`` carry float64, so a value crosses
a topic bit-exactly. ``BatteryState`` is float32 and is informational only.

Battery sign: the cores use ``i_b_a > 0`` while discharging (paper sign);
``sensor_msgs/BatteryState.current`` is negative while discharging (ROS sign). The one
place that flips the sign is :func:`battery_to_msg` / :func:`battery_from_msg`.
"""

from __future__ import annotations

import array
import math
from dataclasses import dataclass
from typing import Mapping, Optional, Sequence, Tuple

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import BatteryState, JointState
from std_msgs.msg import Header

from ibev_msgs_py.contract import NS_PER_S

#: Joint names of ``plant/joint_states`` (a flexible shaft adds ``final_drive``).
MOTOR_JOINT = "motor"
WHEEL_JOINT = "wheel"
FINAL_DRIVE_JOINT = "final_drive"


# --------------------------------------------------------------------------- stamps
def ns_to_time(stamp_ns: int) -> Time:
    """Integer nanoseconds -> ``builtin_interfaces/Time`` (exact; accepts 0 .. 2**63-1)."""
    t = Time()
    set_time(t, stamp_ns)
    return t


def time_to_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds (exact)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def header(stamp_ns: int, frame_id: str = "") -> Header:
    """A ``std_msgs/Header`` with the stamp of ``stamp_ns``."""
    return Header(stamp=ns_to_time(stamp_ns), frame_id=frame_id)


def set_time(stamp: Time, stamp_ns: int) -> None:
    """Write ``stamp_ns`` into an existing ``Time``; negative stamps and stamps past
    int32 seconds fail (``ValueError``)."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f"stamp_ns must be >= 0, got {stamp_ns}")
    sec, nsec = divmod(stamp_ns, NS_PER_S)
    if sec > 2**31 - 1:
        raise ValueError(f"stamp_ns={stamp_ns} overflows builtin_interfaces/Time.sec (int32)")
    stamp.sec, stamp.nanosec = sec, nsec


def _float64s(values) -> array.array:
    """float64 values as the ``array('d')`` a rosidl sequence<double> field takes as is.

    A list would be checked element by element by the generated setter (~10x slower)."""
    out = array.array("d")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return out


def _reuse(out, msg_type, stamp_ns: int):
    """``out`` (a message to refill) or a new ``msg_type``, with the stamp set.

    Refilling one message per publisher is safe: ``publish`` serialises before it
    returns, and a new message costs ~10x a refill in rclpy's generated classes."""
    msg = msg_type() if out is None else out
    set_time(msg.header.stamp, stamp_ns)
    return msg


def stamp_of(msg) -> int:
    """Integer-nanosecond ``header.stamp`` of any stamped message (or of a ``Header``)."""
    hdr = msg if isinstance(msg, Header) else msg.header
    return time_to_ns(hdr.stamp)


# --------------------------------------------------------------------------- clock
def clock_to_msg(stamp_ns: int, out: Optional[Clock] = None) -> Clock:
    """``rosgraph_msgs/Clock`` for simulated time ``stamp_ns`` (refills ``out`` if given)."""
    msg = Clock() if out is None else out
    set_time(msg.clock, stamp_ns)
    return msg


def clock_from_msg(msg: Clock) -> int:
    """Simulated time of a ``Clock`` message in integer nanoseconds."""
    return time_to_ns(msg.clock)


# --------------------------------------------------------------------------- labelled vector
@dataclass(frozen=True)
class Labelled:
    """Decoded labelled vector (``sensor_msgs/JointState`` used as a stamped float64 array).

    Attributes
    ----------
    stamp_ns : int
    names : tuple of str, length n
    values : numpy.ndarray, shape (n,), float64
    variances : numpy.ndarray or None, shape (n,), float64 (None when the message has none)
    """

    stamp_ns: int
    names: Tuple[str, ...]
    values: np.ndarray
    variances: Optional[np.ndarray]

    def as_dict(self) -> dict:
        """``{label: value}`` (float)."""
        return {n: float(v) for n, v in zip(self.names, self.values)}

    def select(self, names: Sequence[str]) -> np.ndarray:
        """Values in the order of ``names``; a missing label fails with the labels held."""
        index = {n: i for i, n in enumerate(self.names)}
        missing = [n for n in names if n not in index]
        if missing:
            raise KeyError(
                f"labels {missing} not in the message; it holds: {', '.join(self.names)}"
            )
        return np.array([self.values[index[n]] for n in names], dtype=np.float64)


def labelled_to_msg(
    stamp_ns: int,
    names: Sequence[str],
    values,
    variances=None,
    out: Optional[JointState] = None,
) -> JointState:
    """Build a labelled vector message (or refill ``out``, a message from an earlier call).

    Parameters
    ----------
    stamp_ns : int
        Header stamp (ns).
    names : sequence of str, length n
        Labels with units (``"omega_m_radps"``).
    values : array_like, shape (n,)
        Values (float64, copied exactly).
    variances : array_like, shape (n,), optional
        Put in ``velocity`` (e.g. diag(P) of a Kalman filter).
    out : JointState, optional
        Message to refill (its names are replaced only when they differ).
    """
    vals = np.asarray(values, dtype=np.float64).reshape(-1)
    if vals.shape[0] != len(names):
        raise ValueError(f"values has {vals.shape[0]} entries but names has {len(names)}")
    var = None
    if variances is not None:
        var = np.asarray(variances, dtype=np.float64).reshape(-1)
        if var.shape[0] != len(names):
            raise ValueError(
                f"variances has {var.shape[0]} entries but names has {len(names)}"
            )
    msg = _reuse(out, JointState, stamp_ns)
    _set_names(msg, names)
    msg.position = _float64s(vals)
    msg.velocity = _float64s(var) if var is not None else array.array("d")
    return msg


def _set_names(msg: JointState, names: Sequence[str]) -> None:
    names = [str(n) for n in names]
    if msg.name != names:  # a refilled message keeps its names (the setter checks each)
        msg.name = names


def labelled_from_msg(msg: JointState) -> Labelled:
    """Decode a labelled vector message (see :func:`labelled_to_msg`)."""
    names = tuple(msg.name)
    values = np.array(msg.position, dtype=np.float64)
    if values.shape[0] != len(names):
        raise ValueError(
            f"labelled vector has {len(names)} names but {values.shape[0]} positions"
        )
    variances = np.array(msg.velocity, dtype=np.float64) if len(msg.velocity) else None
    if variances is not None and variances.shape[0] != len(names):
        raise ValueError(
            f"labelled vector has {len(names)} names but {variances.shape[0]} variances"
        )
    return Labelled(time_to_ns(msg.header.stamp), names, values, variances)


def energy_to_msg(stamp_ns: int, energy: Mapping[str, float],
                  out: Optional[JointState] = None) -> JointState:
    """``plant/energy``: the plant's cumulative bookkeeping as a labelled vector (sorted labels)."""
    names = sorted(energy)
    return labelled_to_msg(stamp_ns, names, [float(energy[n]) for n in names], out=out)


def energy_from_msg(msg: JointState) -> Tuple[int, dict]:
    """``plant/energy`` -> ``(stamp_ns, {label: float})``."""
    lab = labelled_from_msg(msg)
    return lab.stamp_ns, lab.as_dict()


# --------------------------------------------------------------------------- joint states
@dataclass(frozen=True)
class JointSample:
    """Decoded ``plant/joint_states``: per joint position (rad), velocity (rad/s), effort (N*m)."""

    stamp_ns: int
    names: Tuple[str, ...]
    position_rad: np.ndarray
    velocity_radps: np.ndarray
    effort_nm: np.ndarray

    def velocity_of(self, joint: str) -> float:
        """Velocity of ``joint`` (rad/s); unknown joints fail with the joints held."""
        try:
            return float(self.velocity_radps[self.names.index(joint)])
        except ValueError:
            raise KeyError(f"joint {joint!r} not in {', '.join(self.names)}") from None

    @property
    def motor_speed_radps(self) -> float:
        """The measured output y of speed models (motor velocity)."""
        return self.velocity_of(MOTOR_JOINT)


def joint_states_to_msg(
    stamp_ns: int,
    names: Sequence[str],
    position_rad,
    velocity_radps,
    effort_nm,
    out: Optional[JointState] = None,
) -> JointState:
    """``plant/joint_states``; NaN where a value is not measured (e.g. an unmodelled angle).

    ``out``: a message from an earlier call to refill."""
    n = len(names)
    arrays = [np.asarray(a, dtype=np.float64).reshape(-1) for a in
              (position_rad, velocity_radps, effort_nm)]
    for label, arr in zip(("position_rad", "velocity_radps", "effort_nm"), arrays):
        if arr.shape[0] != n:
            raise ValueError(f"{label} has {arr.shape[0]} entries, expected {n} (one per joint)")
    msg = _reuse(out, JointState, stamp_ns)
    _set_names(msg, names)
    msg.position, msg.velocity, msg.effort = (_float64s(a) for a in arrays)
    return msg


def joint_states_from_msg(msg: JointState) -> JointSample:
    """Decode ``plant/joint_states`` (empty fields become NaN arrays of the joint count)."""
    names = tuple(msg.name)
    n = len(names)

    def arr(field, label):
        a = np.array(field, dtype=np.float64)
        if a.shape[0] == 0:
            return np.full(n, np.nan)
        if a.shape[0] != n:
            raise ValueError(f"joint_states {label} has {a.shape[0]} entries for {n} joints")
        return a

    return JointSample(time_to_ns(msg.header.stamp), names, arr(msg.position, "position"),
                       arr(msg.velocity, "velocity"), arr(msg.effort, "effort"))


# --------------------------------------------------------------------------- battery
@dataclass(frozen=True)
class BatterySample:
    """Decoded ``plant/battery`` in ibev sign (``i_b_a > 0`` discharging). float32 precision."""

    stamp_ns: int
    v_b_v: float
    i_b_a: float
    soc_frac: float
    charge_ah: float
    capacity_ah: float
    temp_c: float


def battery_to_msg(
    stamp_ns: int,
    v_b_v: float,
    i_b_a: float,
    soc_frac: float,
    capacity_ah: float = math.nan,
    temp_c: float = math.nan,
    out: Optional[BatteryState] = None,
) -> BatteryState:
    """``plant/battery`` from ibev-sign values; flips the current to the ROS sign.

    ``charge = soc * capacity`` (Ah); ``temperature`` NaN unless the model has one;
    ``out``: a message from an earlier call to refill.
    """
    msg = _reuse(out, BatteryState, stamp_ns)
    msg.voltage = float(v_b_v)
    msg.current = -float(i_b_a)  # ROS sign: negative while discharging
    msg.percentage = float(soc_frac)
    msg.capacity = float(capacity_ah)
    msg.design_capacity = float(capacity_ah)
    msg.charge = float(soc_frac) * float(capacity_ah)
    msg.temperature = float(temp_c)
    msg.present = True
    msg.power_supply_status = (
        BatteryState.POWER_SUPPLY_STATUS_DISCHARGING if i_b_a > 0
        else BatteryState.POWER_SUPPLY_STATUS_CHARGING if i_b_a < 0
        else BatteryState.POWER_SUPPLY_STATUS_NOT_CHARGING
    )
    return msg


def battery_from_msg(msg: BatteryState) -> BatterySample:
    """Decode ``plant/battery``; flips the current back to the ibev sign."""
    return BatterySample(time_to_ns(msg.header.stamp), float(msg.voltage), -float(msg.current),
                         float(msg.percentage), float(msg.charge), float(msg.capacity),
                         float(msg.temperature))


# --------------------------------------------------------------------------- vector3 scalars
def vector3_to_msg(stamp_ns: int, x: float, y: float = 0.0, z: float = 0.0,
                   frame_id: str = "", out: Optional[Vector3Stamped] = None) -> Vector3Stamped:
    """A stamped float64 triple (``geometry_msgs/Vector3Stamped``); refills ``out`` if given."""
    msg = _reuse(out, Vector3Stamped, stamp_ns)
    if msg.header.frame_id != frame_id:
        msg.header.frame_id = frame_id
    v = msg.vector
    v.x, v.y, v.z = float(x), float(y), float(z)
    return msg


def vector3_from_msg(msg: Vector3Stamped) -> Tuple[int, float, float, float]:
    """``(stamp_ns, x, y, z)``."""
    v = msg.vector
    return time_to_ns(msg.header.stamp), float(v.x), float(v.y), float(v.z)


@dataclass(frozen=True)
class Command:
    """Decoded ``control/command``: duty, unsaturated duty, integrator state."""

    stamp_ns: int
    u_c: float
    u_unsat: float
    x_i: float


def command_to_msg(stamp_ns: int, u_c: float, u_unsat: float, x_i: float,
                   out: Optional[Vector3Stamped] = None) -> Vector3Stamped:
    """``control/command``: x = duty u_c, y = unsaturated command, z = integrator state."""
    return vector3_to_msg(stamp_ns, u_c, u_unsat, x_i, out=out)


def command_from_msg(msg: Vector3Stamped) -> Command:
    """Decode ``control/command``."""
    return Command(*vector3_from_msg(msg))


def motor_to_msg(stamp_ns: int, i_m_a: float, v_m_v: float, v_b_v: float,
                 out: Optional[Vector3Stamped] = None) -> Vector3Stamped:
    """``plant/motor``: x = motor current, y = motor voltage, z = battery voltage (float64)."""
    return vector3_to_msg(stamp_ns, i_m_a, v_m_v, v_b_v, out=out)


def motor_from_msg(msg: Vector3Stamped) -> Tuple[int, float, float, float]:
    """``(stamp_ns, i_m_a, v_m_v, v_b_v)``."""
    return vector3_from_msg(msg)


def grade_to_msg(stamp_ns: int, grade_frac: float,
                 out: Optional[Vector3Stamped] = None) -> Vector3Stamped:
    """``reference/grade``: x = road grade (rise/run)."""
    return vector3_to_msg(stamp_ns, grade_frac, out=out)


def grade_from_msg(msg: Vector3Stamped) -> Tuple[int, float]:
    """``(stamp_ns, grade_frac)``."""
    stamp, x, _, _ = vector3_from_msg(msg)
    return stamp, x


# --------------------------------------------------------------------------- speeds
def speed_to_msg(stamp_ns: int, speed_mps: float, frame_id: str = "",
                 out: Optional[TwistStamped] = None) -> TwistStamped:
    """``reference/speed`` / ``plant/vehicle_speed``: twist.linear.x = speed (m/s)."""
    msg = _reuse(out, TwistStamped, stamp_ns)
    if msg.header.frame_id != frame_id:
        msg.header.frame_id = frame_id
    msg.twist.linear.x = float(speed_mps)
    return msg


def speed_from_msg(msg: TwistStamped) -> Tuple[int, float]:
    """``(stamp_ns, speed_mps)``."""
    return time_to_ns(msg.header.stamp), float(msg.twist.linear.x)


# --------------------------------------------------------------------------- end of cycle
def end_to_msg(last_stamp_ns: int, cycle_name: str) -> Header:
    """``reference/end``: stamp = time of the last step, frame_id = cycle name."""
    return header(last_stamp_ns, cycle_name)


def end_from_msg(msg: Header) -> Tuple[int, str]:
    """``(last_stamp_ns, cycle_name)``."""
    return time_to_ns(msg.stamp), str(msg.frame_id)


def start_to_msg(t0_ns: int) -> Header:
    """``plant/start``: stamp = t_0, the stamp of step 0 (the run's time origin)."""
    return header(t0_ns, "")


# --------------------------------------------------------------------------- diagnostics
def indices_to_msg(stamp_ns: int, values: Mapping[str, object], name: str = "energy",
                   message: str = "") -> DiagnosticArray:
    """``energy/indices``: one DiagnosticStatus with key/value pairs (floats as ``repr``)."""
    status = DiagnosticStatus(level=DiagnosticStatus.OK, name=name, message=message)
    status.values = [KeyValue(key=str(k), value=repr(float(v)) if isinstance(v, float) else str(v))
                     for k, v in values.items()]
    return DiagnosticArray(header=header(stamp_ns), status=[status])


def indices_from_msg(msg: DiagnosticArray, name: str = "energy") -> Tuple[int, dict]:
    """``(stamp_ns, {key: float or str})`` of the status called ``name``."""
    for status in msg.status:
        if status.name == name:
            out = {}
            for kv in status.values:
                try:
                    out[kv.key] = float(kv.value)
                except ValueError:
                    out[kv.key] = kv.value
            return time_to_ns(msg.header.stamp), out
    raise KeyError(f"no DiagnosticStatus named {name!r} in the message")


def input_counts_to_msg(record: Mapping[str, object]) -> DiagnosticArray:
    """``run/input_counts``: the node's input-counter record (``InputGuard.summary``) as
    JSON under :data:`ibev_msgs_py.inputs_report.RECORD_KEY`; WARN if it rejected or
    dropped anything."""
    import json

    from ibev_msgs_py.inputs_report import RECORD_KEY
    bad = bool(record.get("rejected_total")) or bool(record.get("dropped"))
    status = DiagnosticStatus(level=DiagnosticStatus.WARN if bad else DiagnosticStatus.OK,
                              name=str(record["node"]), message="input counters")
    status.values = [KeyValue(key=RECORD_KEY, value=json.dumps(record, sort_keys=True))]
    return DiagnosticArray(header=header(0), status=[status])
