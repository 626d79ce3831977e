"""Real-driver swap: a vehicle driver written only against the documented topic contract
replaces the simulated plant; profile, estimator, controller and energy monitor run
unchanged in realtime mode.

The driver below knows nothing of ibev's plant: a first-order vehicle
``v' = (b u - v) / tau`` on a wall-clock timer that publishes ``plant/start`` (latched, the
stamp of its step 0) once, then ``plant/joint_states``, ``plant/battery``, ``plant/motor``
and ``plant/vehicle_speed`` stamped with its sample times, applies the latest
``control/command``, and stops after ``reference/end``. Its linear model is a hand-written
JSON file (the controller and estimator take a path).

Three starts: the driver waits for its subscribers (lossless); it streams from its first
moment, before the other nodes exist; the energy monitor comes late. The last two lose
samples; the report must say so, with the counts the bag confirms.
"""

import json
import math
import time

import pytest

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import TwistStamped, Vector3Stamped  # noqa: E402
from sensor_msgs.msg import BatteryState, JointState  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from ibev_msgs_py import contract, convert  # noqa: E402
from ibev_msgs_py.ros import (IbevNode, make_executor, matched_pubs, matched_subs,  # noqa: E402
                              publish_start, spin_nodes)

pytestmark = pytest.mark.ros

RATE_HZ = 50.0
TAU_S, B_MPS, N_RATIO = 1.5, 40.0, 8.0  # stand-in vehicle: time constant, speed/duty, gear


class FirstOrderDriver(IbevNode):
    """A vehicle driver node written against the contract table only."""

    def __init__(self, expected_sample_subscribers, wait=True, **kw):
        super().__init__("vehicle_driver", **kw)
        self.dt_ns = contract.dt_ns_from_rate(RATE_HZ)
        self.v_mps, self.u, self.k, self.t0_ns = 0.0, 0.0, 0, None
        self.end_ns = None
        self.commands = 0
        self.pubs = {n: self.pub(t, n) for n, t in (
            (contract.JOINT_STATES, JointState), (contract.BATTERY, BatteryState),
            (contract.MOTOR, Vector3Stamped), (contract.VEHICLE_SPEED, TwistStamped))}
        cmd = self.sub(Vector3Stamped, contract.COMMAND, self._on_command)
        self.sub(Header, contract.PROFILE_END, self._on_end)
        checks = [("a command publisher", matched_pubs(cmd, 1)),
                  ("sample subscribers", matched_subs(self.pubs[contract.JOINT_STATES],
                                                      expected_sample_subscribers))]
        self.start_pub = None
        if wait:
            self.when_ready(checks, self._start, timeout_s=300.0)
        else:
            self._start()  # streams from its first moment, whoever listens

    def _on_command(self, msg):
        u = convert.command_from_msg(msg).u_c
        if math.isfinite(u) and -1.0 <= u <= 1.0:
            self.u = u
            self.commands += 1

    def _on_end(self, msg):
        self.end_ns, _ = convert.end_from_msg(msg)

    def _start(self):
        self.t0_ns = self.get_clock().now().nanoseconds
        self.start_pub = publish_start(self, self.t0_ns)  # before the first sample
        self._sample()
        self.create_timer(1.0 / RATE_HZ, self.guard(self._tick))

    def _tick(self):
        if self.end_ns is not None and self.t0_ns + self.k * self.dt_ns >= self.end_ns:
            self.finish()
            return
        a = math.exp(-(self.dt_ns * 1e-9) / TAU_S)
        self.v_mps = B_MPS * self.u + (self.v_mps - B_MPS * self.u) * a
        self.k += 1
        self._sample()

    def _sample(self):
        stamp = self.t0_ns + self.k * self.dt_ns  # sample times on the step grid
        omega = N_RATIO * self.v_mps
        i_m = 50.0 * self.u
        v_b = 72.0
        p = self.pubs
        p[contract.JOINT_STATES].publish(convert.joint_states_to_msg(
            stamp, ["motor", "wheel"], [math.nan, math.nan], [omega, self.v_mps],
            [0.5 * i_m, math.nan]))
        p[contract.BATTERY].publish(convert.battery_to_msg(stamp, v_b, i_m * self.u, 0.9,
                                                           capacity_ah=100.0))
        p[contract.MOTOR].publish(convert.motor_to_msg(stamp, i_m, self.u * v_b, v_b))
        p[contract.VEHICLE_SPEED].publish(convert.speed_to_msg(stamp, self.v_mps))


def _bag_steps(run_dir, topic):
    """Steps of ``topic`` recorded in the run's bag, on the grid of the recorded
    ``plant/start`` (the ground truth of what arrived)."""
    from ibev_energy.monitor.bag import deserialize, iter_contract_messages
    from ibev_msgs_py.validate import stamp_of
    t0, stamps = None, []
    for name, msgtype, _t, raw in iter_contract_messages(run_dir / "bag"):
        if name == contract.PLANT_START:
            t0 = stamp_of(name, deserialize(raw, msgtype))
        elif name == topic:
            stamps.append(stamp_of(name, deserialize(raw, msgtype)))
    assert t0 is not None, "plant/start is not in the bag"
    dt_ns = contract.dt_ns_from_rate(RATE_HZ)
    return {round((st - t0) / dt_ns) for st in stamps}


def _swap_run(tmp_path, ctx, start):
    """One realtime run with the driver; ``start``: ``wait`` (it waits for its
    subscribers), ``stream`` (it streams before the others exist), ``late_monitor``."""
    from ibev_controller.node import ControllerNode, ControllerNodeParams
    from ibev_energy.monitor.monitor_node import EnergyMonitor, MonitorNodeParams
    from ibev_estimator.node import EstimatorNode, EstimatorNodeParams
    from ibev_profiles.node import ProfileNode, ProfileParams

    cycle = tmp_path / "hill_start.csv"
    cycle.write_text("# test cycle: 0 -> 20 km/h in 1 s, held 2 s\ntime_s,speed_kmh\n"
                     "0,0\n1,20\n2,20\n3,20\n")
    model = tmp_path / "first_order.json"
    model.write_text(json.dumps({
        "A": [[-1.0 / TAU_S]], "B": [N_RATIO * B_MPS / TAU_S], "C": [1.0], "c": [0.0],
        "x_op": [0.0], "u_op": 0.0, "state_names": ["omega_m_radps"], "excluded": [],
        "output_name": "omega_m_radps", "speed_to_output": N_RATIO, "model": "",
        "source": "manual"}))
    run_dir = tmp_path / "run"
    rt = {"rate_hz": RATE_HZ, "time_mode": "realtime"}
    kw = {"context": ctx}
    ex = make_executor("events", context=ctx)

    def monitor():
        return EnergyMonitor(params=MonitorNodeParams(run_dir=str(run_dir), cycle="hill_start",
                                                      **rt), **kw)

    def loop_nodes(mon):  # mon: 1 when the monitor's subscriptions count at start-up
        return [
            ProfileNode(params=ProfileParams(cycle=str(cycle), expected_subscribers=1 + mon,
                                             expected_end_subscribers=3 + mon, **rt), **kw),
            ControllerNode(params=ControllerNodeParams(
                linear_model_path=str(model), q_diag="1.0,100.0", r=1.0,
                expected_subscribers=2 + mon, **rt), **kw),
            EstimatorNode(params=EstimatorNodeParams(
                linear_model_path=str(model), x0_source="zeros", expected_subscribers=1 + mon,
                **rt), **kw),
        ]

    nodes = []
    if start == "stream":
        driver = FirstOrderDriver(expected_sample_subscribers=0, wait=False, **kw)
        ex.add_node(driver)
        # at least 10 samples go out to nobody: counted, not timed (a busy machine is slow)
        t_end = time.monotonic() + 60.0
        while driver.k < 10:
            assert time.monotonic() < t_end, f"the driver sent {driver.k} samples in 60 s"
            ex.spin_once(timeout_sec=0.01)
        nodes = [monitor()] + loop_nodes(0) + [driver]
    elif start == "late_monitor":
        # the driver waits for profile and estimator only; the monitor joins 0.5 s later
        driver = FirstOrderDriver(expected_sample_subscribers=2, **kw)
        nodes = loop_nodes(0) + [driver]
        for n in nodes:
            ex.add_node(n)
        t_end = time.monotonic() + 60.0
        while driver.k < 25:
            assert time.monotonic() < t_end, "the driver did not start"
            ex.spin_once(timeout_sec=0.01)
        nodes = [monitor()] + nodes
    else:
        driver = FirstOrderDriver(expected_sample_subscribers=3, **kw)
        nodes = [monitor()] + loop_nodes(1) + [driver]
    for n in nodes:
        if n not in ex.get_nodes():
            ex.add_node(n)
    assert spin_nodes(nodes, ex, timeout_s=600.0)
    assert [n.failure for n in nodes if n.failure] == []
    ex.shutdown()
    for n in nodes:
        n.destroy_node()
    return driver, json.loads((run_dir / "report.json").read_text()), run_dir


def test_driver_swap_realtime(tmp_path, ros_context):
    driver, rep, _ = _swap_run(tmp_path, ros_context, "wait")
    n_steps = 150  # 3 s at 50 Hz
    assert driver.commands >= n_steps - 1
    assert rep["complete"] is True and "lossless" not in rep
    assert rep["energy_source"] == "sampled"
    assert rep["missing_steps"] == 0 and rep["rejected_total"] == 0
    assert rep["steps"] == n_steps
    assert math.isfinite(rep["E4_Wh"]) and rep["E4_Wh"] > 0.0
    # the unchanged controller drives the foreign vehicle to the reference
    v_end_kmh = driver.v_mps * 3.6
    assert 15.0 < v_end_kmh < 25.0


@pytest.mark.parametrize("start", ["stream", "late_monitor"])
def test_a_driver_that_streams_early_or_a_late_monitor_is_reported_lossy(tmp_path,
                                                                       ros_context, start):
    """Samples sent before a node listens are gone (volatile topics). Every node takes step
    0 from ``plant/start``, so the report counts exactly what the bag lacks, and says
    ``lossless: false``; the run still ends at the cycle's last step."""
    driver, rep, run_dir = _swap_run(tmp_path, ros_context, start)
    n_steps = 150
    assert rep["complete"] is True
    assert rep["lossless"] is False and rep["missing_steps"] > 0
    got = _bag_steps(run_dir, contract.JOINT_STATES)
    assert min(got) > 0  # the first samples were never recorded
    lost = n_steps - len({k for k in got if 0 <= k < n_steps})
    assert rep["missing_by_topic"][contract.JOINT_STATES] == lost
    assert rep["end_step"] == n_steps - 1  # one grid for every node: the profile's end
