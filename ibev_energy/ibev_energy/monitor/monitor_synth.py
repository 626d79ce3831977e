"""Synthetic contract message streams with analytic energies (for tests and examples).

:func:`synthetic_run` yields ``(topic, message)`` pairs in the order of the sim-mode
lock-step protocol for a toy run whose signals are chosen so every report field has a
closed form: constant motor current, motor voltage, battery voltage and torque (so every
power is constant and both the plant bookkeeping and the sampled trapezoid are exact),
a speed ramp, a reference a constant offset above the speed, and a saturated command on
every ``sat_every``-th step. :class:`SynthSpec` holds the constants and the expected
figures. The messages are built with :mod:`ibev_msgs_py.convert` (rclpy message classes,
no rclpy init needed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, Iterator, Tuple

from ibev_msgs_py import contract, convert


@dataclass(frozen=True)
class SynthSpec:
    """Constants of the synthetic run (all assumed, chosen for round numbers)."""

    n_steps: int = 200
    rate_hz: float = 100.0
    i_m_a: float = 50.0
    v_m_v: float = 36.0
    v_b_v: float = 72.0
    torque_m_nm: float = 20.0
    omega_per_mps: float = 18.9  # motor rad/s per vehicle m/s (about the 5.3 ratio / 0.28 m)
    accel_mps2: float = 1.0
    ref_offset_mps: float = 0.1
    soc_per_step: float = 1e-5
    duty: float = 0.5
    sat_every: int = 10
    with_plant_energy: bool = True
    cycle: str = "synthetic"

    def __post_init__(self):
        if self.n_steps < 2:
            raise ValueError(f"n_steps must be >= 2, got {self.n_steps}")
        if self.sat_every < 1:
            raise ValueError(f"sat_every must be >= 1, got {self.sat_every}")

    @property
    def dt_ns(self) -> int:
        return contract.dt_ns_from_rate(self.rate_hz)

    @property
    def dt_s(self) -> float:
        return self.dt_ns * 1e-9

    def speed_mps(self, k: int) -> float:
        return self.accel_mps2 * k * self.dt_s

    def soc(self, k: int) -> float:
        return 1.0 - self.soc_per_step * k

    def saturated(self, k: int) -> bool:
        return k % self.sat_every == 0

    def plant_energy(self, k_end: int) -> Dict[str, float]:
        """Cumulative bookkeeping over [0, t_{k_end}] (constant powers: exact)."""
        t = k_end * self.dt_s
        e4 = self.v_b_v * self.i_m_a * t
        return {
            "E1_V2s": self.v_m_v ** 2 * t,
            "E2_J": self.torque_m_nm * self.omega_per_mps * self.accel_mps2 * t * t / 2.0,
            "E3_J": self.v_m_v * self.i_m_a * t,
            "E4_J": e4, "E4_traction_J": e4, "E4_regen_J": 0.0, "friction_brake_J": 0.0,
            "J1": self.duty ** 2 * t, "J2": 1.0 * t, "J3": self.duty * self.i_m_a * t,
            "J4": math.nan,
        }

    def expected(self) -> Dict[str, float]:
        """Closed-form report figures of a complete run."""
        n, dt = self.n_steps, self.dt_s
        exp = {
            "steps": n,
            "duration_s": n * dt,
            "distance_km": sum(self.speed_mps(k) * dt for k in range(n)) / 1000.0,
            "speed_rmse_kmh": self.ref_offset_mps * 3.6,
            "speed_max_err_kmh": self.ref_offset_mps * 3.6,
            "saturated_s": sum(1 for k in range(n) if self.saturated(k)) * dt,
            "soc_start": 1.0,
            "soc_end": self.soc(n - 1),
        }
        if self.with_plant_energy:
            pe = self.plant_energy(n)
            exp.update(E1_V2s=pe["E1_V2s"], E3_Wh=pe["E3_J"] / 3600.0, E4_Wh=pe["E4_J"] / 3600.0,
                       J1=pe["J1"])
        else:
            span = (n - 1) * dt  # trapezoid over the samples t_0 .. t_{n-1}
            exp.update(E1_V2s=self.v_m_v ** 2 * span,
                       E3_Wh=self.v_m_v * self.i_m_a * span / 3600.0,
                       E4_Wh=self.v_b_v * self.i_m_a * span / 3600.0,
                       J1=self.duty ** 2 * n * dt)  # held command: n full steps
        return exp


def step_messages(spec: SynthSpec, k: int) -> Iterator[Tuple[str, Any]]:
    """The messages of step k in lock-step order (clock ... command, plant/energy;
    ``plant/start`` before step 0)."""
    t = contract.stamp_ns(k, spec.dt_ns)
    v = spec.speed_mps(k)
    w = spec.omega_per_mps * v
    if k == 0:  # the start protocol: the plant's t_0 (0 in sim) before its first sample
        yield contract.PLANT_START, convert.start_to_msg(0)
    yield contract.CLOCK, convert.clock_to_msg(t)
    yield contract.JOINT_STATES, convert.joint_states_to_msg(
        t, ["motor", "wheel"], [math.nan, math.nan], [w, v / 0.28],
        [spec.torque_m_nm, math.nan])
    yield contract.BATTERY, convert.battery_to_msg(t, spec.v_b_v, spec.i_m_a, spec.soc(k),
                                                   capacity_ah=100.0)
    yield contract.MOTOR, convert.motor_to_msg(t, spec.i_m_a, spec.v_m_v, spec.v_b_v)
    yield contract.VEHICLE_SPEED, convert.speed_to_msg(t, v)
    yield contract.PLANT_STATE, convert.labelled_to_msg(
        t, ["omega_m_radps", "i_m_a", "soc_frac"], [w, spec.i_m_a, spec.soc(k)])
    yield contract.SPEED_REFERENCE, convert.speed_to_msg(t, v + spec.ref_offset_mps)
    if k == spec.n_steps - 1:
        yield contract.PROFILE_END, convert.end_to_msg(t, spec.cycle)
    yield contract.ESTIMATE, convert.labelled_to_msg(
        t, ["omega_m_radps", "i_m_a"], [w, spec.i_m_a], [0.1, 0.2])
    unsat = spec.duty * (1.5 if spec.saturated(k) else 1.0)
    yield contract.COMMAND, convert.command_to_msg(t, spec.duty, unsat, 0.01 * k)
    if spec.with_plant_energy:
        yield contract.PLANT_ENERGY, convert.energy_to_msg(
            contract.stamp_ns(k + 1, spec.dt_ns), spec.plant_energy(k + 1))


def synthetic_run(spec: SynthSpec) -> Iterator[Tuple[str, Any]]:
    """All messages of the run, step 0 .. n_steps-1, in lock-step order."""
    for k in range(spec.n_steps):
        yield from step_messages(spec, k)


def write_synthetic_bag(path, spec: SynthSpec, namespace: str = "/",
                        messages=None, run_meta: Dict[str, Any] = None, close: bool = True):
    """Record ``messages`` (default: :func:`synthetic_run`) into a new bag as the monitor
    would: serialized with rclpy's CDR serializer (the bytes a raw subscription receives),
    resolved names, the monitor's metadata. Returns the
    :class:`~ibev_energy.monitor.bag.BagRecorder` (closed unless ``close=False``)."""
    from rclpy.serialization import serialize_message

    from ibev_energy.monitor import bag as bagio

    meta = {"rate_hz": spec.rate_hz, "origin_ns": 0, "time_mode": "sim",
            "namespace": namespace, "model": "synthetic", "cycle": spec.cycle}
    meta.update(run_meta or {})
    topics = [(bagio.resolve(namespace, n), t) for n, t in bagio.recorded_topics()]
    rec = bagio.BagRecorder(path, topics, meta,
                            run_meta_topic=bagio.resolve(namespace, bagio.RUN_META_TOPIC))
    for topic, msg in (synthetic_run(spec) if messages is None else messages):
        rec.write(bagio.resolve(namespace, topic), serialize_message(msg))
    if close:
        rec.close()
    return rec
