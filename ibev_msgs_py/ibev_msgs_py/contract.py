"""The ibev topic contract: every topic of the loop, its type, fields, units and QoS.

This module is the single source of truth for what crosses a process boundary. Nodes,
the bag recorder, ``ibev-analyse`` and a real vehicle driver node all refer to it. The
README's topic table is generated from :data:`TOPICS` by :func:`markdown_table` (a test
checks that the two agree).

Conventions
-----------
* All names are *relative*, so a whole vehicle can be namespaced (``-r __ns:=/car1``).
* Every loop message carries ``header.stamp`` = the time of the control step it belongs
  to, ``t_k = t_0 + k * dt_ns`` nanoseconds (integer arithmetic, no float drift). In
  ``sim`` mode ``t_0 = 0`` and this is simulated time published on ``clock``; in
  ``realtime`` mode it is the driver's sample time, and ``t_0`` is what the driver
  publishes once on ``plant/start`` (latched) before its first sample. A message that
  answers step k carries the stamp of step k.
* SI units everywhere; the unit is part of every label (``omega_m_radps``).
* ROS sign convention for the battery (``sensor_msgs/BatteryState``): current is
  negative while discharging. Everywhere else in ibev (cores, reports) battery current
  ``i_b_a`` is positive while discharging, as in the paper.
* "Labelled vector" = ``sensor_msgs/JointState`` used as a stamped, labelled float64
  array: ``name`` holds the labels, ``position`` the values and (optionally)
  ``velocity`` the variances. We use it because it is the only standard stamped message
  with a labelled float64 array; ``std_msgs/Float64MultiArray`` has no stamp, and
  ``BatteryState`` is float32, too coarse for energy integrals.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

#: Time stamps are integer nanoseconds; the control period of a run is ``dt_ns``.
NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class QosSpec:
    """Quality of service of one topic (plain data, mapped to rclpy QoS by the nodes)."""

    reliability: str = "reliable"  # "reliable" | "best_effort"
    durability: str = "volatile"  # "volatile" | "transient_local"
    depth: int = 100  # deep enough that lock-step never drops a step


#: Loop topics: reliable, volatile, deep queue.
LOOP_QOS = QosSpec()
#: Latched one-shot topics (end of cycle): late joiners still get it.
LATCHED_QOS = QosSpec(durability="transient_local", depth=1)
#: Latched records sent once by each of several nodes: a reader keeps one per writer (depth
#: 1 would keep only the newest of records that arrive together).
RECORDS_QOS = QosSpec(durability="transient_local", depth=10)
#: Low-rate status topics.
STATUS_QOS = QosSpec(depth=10)
#: Flow-control acknowledgements: only the newest one matters (a newer one supersedes it).
ACK_QOS = QosSpec(depth=1)


@dataclass(frozen=True)
class Topic:
    """One row of the topic contract."""

    name: str  # relative topic name
    msg_type: str  # ROS interface, "pkg/msg/Type"
    publisher: str  # node that publishes it in the simulated stack
    fields: str  # which fields are used and how
    units: str
    stamp: str  # what header.stamp means
    qos: QosSpec = LOOP_QOS
    in_loop: bool = True  # one message per control step (counted by the energy monitor)


CLOCK = "clock"
JOINT_STATES = "plant/joint_states"
BATTERY = "plant/battery"
MOTOR = "plant/motor"
VEHICLE_SPEED = "plant/vehicle_speed"
PLANT_STATE = "plant/state"
PLANT_ENERGY = "plant/energy"
SPEED_REFERENCE = "reference/speed"
GRADE_REFERENCE = "reference/grade"
PROFILE_END = "reference/end"
ESTIMATE = "estimator/state"
COMMAND = "control/command"
ENERGY_INDICES = "energy/indices"
ENERGY_ACK = "energy/ack"
PLANT_START = "plant/start"
INPUT_COUNTS = "run/input_counts"

TOPICS: Tuple[Topic, ...] = (
    Topic(CLOCK, "rosgraph_msgs/msg/Clock", "plant (sim mode)",
          "clock = t_k", "ns", "-",
          in_loop=True),
    Topic(PLANT_START, "std_msgs/msg/Header", "plant / vehicle driver",
          "stamp = t_0, the stamp of step 0: the run's time origin and step grid "
          "(t_k = t_0 + k dt_ns); published once, before the first sample (sim: t_0 = 0). "
          "realtime: every node takes its step 0 from it and holds what arrives before it",
          "ns", "t_0", qos=LATCHED_QOS, in_loop=False),
    Topic(JOINT_STATES, "sensor_msgs/msg/JointState", "plant / vehicle driver",
          "name = [motor, wheel] (+ final_drive for flexible shafts); position, velocity, "
          "effort per joint; motor velocity is the measured output y (noisy when noise is on)",
          "rad, rad/s, N*m", "t_k of the sample"),
    Topic(BATTERY, "sensor_msgs/msg/BatteryState", "plant / vehicle driver",
          "voltage, current (ROS sign: < 0 discharging), charge, capacity, percentage "
          "(SOC 0..1), temperature (lead-acid electrolyte, else NaN)",
          "V, A, Ah, Ah, 1, degC", "t_k of the sample"),
    Topic(MOTOR, "geometry_msgs/msg/Vector3Stamped", "plant / vehicle driver",
          "x = measured motor current i_m, y = applied motor voltage V_m (after the drive's "
          "current limiter), z = battery voltage V_b (float64: energy integration; "
          "kalman_im and lqi_ff take the applied duty V_m / (K_c V_b) from it)",
          "A, V, V", "t_k of the sample"),
    Topic(VEHICLE_SPEED, "geometry_msgs/msg/TwistStamped", "plant / vehicle driver",
          "twist.linear.x = vehicle speed", "m/s", "t_k of the sample"),
    Topic(PLANT_STATE, "sensor_msgs/msg/JointState", "plant (simulation only)",
          "labelled vector: name = model state labels with units, position = true state",
          "per label", "t_k of the sample"),
    Topic(PLANT_ENERGY, "sensor_msgs/msg/JointState", "plant (simulation only)",
          "labelled vector: cumulative energy bookkeeping of the plant since t = 0 "
          "(labels carry units, e.g. E4_J); published after integrating step k",
          "per label", "t_{k+1}: end of the integrated interval"),
    Topic(SPEED_REFERENCE, "geometry_msgs/msg/TwistStamped", "profile",
          "twist.linear.x = vehicle speed reference of step k; sim: the answer to clock t_k, "
          "realtime: the answer to plant/vehicle_speed of step k-1 (step 0: to plant/start)",
          "m/s", "t_k it applies to"),
    Topic(GRADE_REFERENCE, "geometry_msgs/msg/Vector3Stamped", "profile (where a grade is set)",
          "x = road grade (rise/run)", "1", "t_k it applies to"),
    Topic(PROFILE_END, "std_msgs/msg/Header", "profile",
          "stamp = time of the last step, frame_id = cycle name; sim: latched once at start-up, realtime: with the last reference",
          "ns", "last t_k", qos=LATCHED_QOS, in_loop=False),
    Topic(ESTIMATE, "sensor_msgs/msg/JointState", "estimator",
          "labelled vector: name = design-model state labels, position = estimate x_hat, "
          "velocity = variances diag(P) (0 for observers without covariance)",
          "per label", "t_k of the measurement it used"),
    Topic(COMMAND, "geometry_msgs/msg/Vector3Stamped", "controller",
          "x = duty command u_c in [-1, 1] (V_m = K_c V_b u_c), y = unsaturated command, "
          "z = integrator state x_i",
          "1, 1, output unit * s", "t_k of the step it answers"),
    Topic(ENERGY_INDICES, "diagnostic_msgs/msg/DiagnosticArray", "energy_monitor",
          "one DiagnosticStatus 'energy' with key/value pairs J1..J4, E1_V2s, E2_Wh, E3_Wh, "
          "E4_Wh, missing_steps, duplicate_steps ... (values as repr(float))",
          "per key", "latest t_k integrated", qos=STATUS_QOS, in_loop=False),
    Topic(INPUT_COUNTS, "diagnostic_msgs/msg/DiagnosticArray",
          "profile, plant, estimator, controller (not a vehicle driver)",
          "one DiagnosticStatus per message: name = the node's fully qualified name, one "
          "key 'inputs_json' = its input counters as JSON ({node, rejected: {topic: {reason: "
          "n}}, rejected_total, dropped: {topic: n}}); published once, when the node "
          "finishes or fails; recorded, and merged into report.json by the monitor",
          "counts", "0 (not a step)", qos=RECORDS_QOS, in_loop=False),
    Topic(ENERGY_ACK, "std_msgs/msg/Header", "energy_monitor (sim mode)",
          "flow control of the lock-step: stamp = that of the newest plant/energy the monitor "
          "has taken (t_{k+1}: it has step k); published every ack_period_steps steps; the "
          "plant (ack_window_steps > 0) publishes no step more than ack_window_steps past it. "
          "Not recorded; a vehicle driver ignores it",
          "ns", "t_{k+1} of the newest plant/energy taken", qos=ACK_QOS, in_loop=False),
)

TOPICS_BY_NAME = {t.name: t for t in TOPICS}


def topic(name: str) -> Topic:
    """Return the contract row of ``name``; unknown names fail with the accepted list."""
    try:
        return TOPICS_BY_NAME[name]
    except KeyError:
        raise KeyError(
            f"unknown topic {name!r}; the contract has: {', '.join(TOPICS_BY_NAME)}"
        ) from None


def loop_topics() -> Tuple[Topic, ...]:
    """Topics with one message per control step (the bag must hold one per step)."""
    return tuple(t for t in TOPICS if t.in_loop)


def markdown_table() -> str:
    """The topic contract as a Markdown table (the README carries this exact text)."""
    head = "| topic (relative) | type | publisher | fields | units | stamp | QoS |\n"
    head += "|---|---|---|---|---|---|---|\n"
    rows = []
    for t in TOPICS:
        q = t.qos
        qos = f"{q.reliability}, {q.durability}, depth {q.depth}"
        rows.append(
            f"| `{t.name}` | `{t.msg_type}` | {t.publisher} | {t.fields} | {t.units} "
            f"| {t.stamp} | {qos} |"
        )
    return head + "\n".join(rows) + "\n"


def stamp_ns(step: int, dt_ns: int) -> int:
    """Stamp of control step ``step`` in integer nanoseconds (exact, no float drift)."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if dt_ns <= 0:
        raise ValueError(f"dt_ns must be > 0, got {dt_ns}")
    return step * dt_ns


def nearest_step(stamp_ns: int, dt_ns: int, origin_ns: int = 0) -> Tuple[int, int]:
    """The step grid's one rule: ``(k, off_ns)``, the step nearest to ``stamp_ns`` on
    ``t_k = origin_ns + k dt_ns`` and the stamp's distance from it (integer maths; a
    jittered driver stamp maps to its step, and the caller judges ``off_ns``)."""
    if dt_ns <= 0:
        raise ValueError(f"dt_ns must be > 0, got {dt_ns}")
    half = dt_ns // 2
    k, rem = divmod(int(stamp_ns) - int(origin_ns) + half, dt_ns)
    return int(k), int(rem - half)


def dt_ns_from_rate(rate_hz: float) -> int:
    """Control period in integer nanoseconds for ``rate_hz`` (accepted: 1 to 10000 Hz)."""
    if not (1.0 <= float(rate_hz) <= 10000.0):
        raise ValueError(f"rate_hz must be in [1, 10000], got {rate_hz}")
    return int(round(NS_PER_S / float(rate_hz)))
