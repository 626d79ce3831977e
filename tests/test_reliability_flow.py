"""Reliability, nothing lost: flow control keeps a slow energy monitor lossless.

The energy monitor is outside the lock-step ring (the plant waits for the controller's
command, never for the monitor), and every loop topic is reliable KEEP_LAST depth 100: a
monitor that falls more than 100 steps behind has samples dropped from its reader history.
Flow control (``composed plan`` sets the plant's ``ack_window_steps`` = 50 when the monitor
runs): the monitor acknowledges on ``energy/ack`` the newest ``plant/energy`` it has taken,
every ``ack_period_steps`` (10), and the plant publishes no step more than the window past
it.

The whole loop (profile, plant, estimator, controller: IMK-1, Kalman, LQI, a 6 s cycle,
600 steps) runs in this process on one executor; the monitor runs on its own executor in a
second thread (on one executor its callbacks would pace the loop by themselves), and it is
deliberately slow: its ``plant/energy`` callback sleeps ``DELAY_S`` per step (a deliberate
load, not a wait for anything), and in the flow-control run it stalls once for ``PAUSE_S``,
longer than the plant's command watchdog. In the run without flow control it takes its
first step only after the loop has finished (an event, not a race against the clock).

* flow control on: zero missing steps, no ``lossless`` key, the energies of the offline
  runner; the plant held steps for the monitor, once for longer than its watchdog timeout,
  and the watchdog did not trip (a hold is not a command fault);
* flow control off, the monitor held until the loop is done: the loop outruns it by the
  whole run, far more than the depth, and it loses steps; the report still reaches the end
  (``complete: true``) and says ``lossless: false``;
* the monitor destroyed mid-run (flow control on): the plant drops flow control once
  (``energy/ack`` has no publisher any more), logs it and finishes the cycle; nobody fails
  and the watchdog does not trip. (A SIGKILLed monitor process stays matched until its DDS
  lease expires; there the plant drops flow control after ``ack_timeout_s``:
  ``tests/test_reliability_faults.py`` kills it under ``run_cycle.sh``.)

Then the parameters: the window's range and mode, what ``composed plan`` sets, and the
monitor's history depth by mode.
"""

import json
import shutil
import threading
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.task import Future  # noqa: E402

from ibev_msgs_py import contract as C  # noqa: E402
from ibev_msgs_py import procs  # noqa: E402
from ibev_msgs_py.errors import ConfigError  # noqa: E402
from ibev_msgs_py.ros import make_executor, spin_nodes  # noqa: E402

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 100.0
DELAY_S = 0.005  # the monitor's extra time per step (its plant/energy callback)
# one stall of the monitor (flow run), longer than the watchdog below; the watchdog itself
# long enough that a test thread descheduled on a loaded machine does not trip it
PAUSE_AT, PAUSE_S = 250, 5.0
WATCHDOG_S = 3.0
#: Deadline of each run's loop and monitor (600 steps: 2-10 s here).
RUN_TIMEOUT_S = 600.0
KILL_AT = 200  # plant/energy messages taken before the monitor is destroyed (killed run)
CYCLE = """# flow test cycle: 0 -> 30 km/h in 3 s, held to 6 s
time_s,speed_kmh
0,0
3,30
6,30
"""
#: Fields equal to the offline runner (the plant's books and the per-step statistics).
EXACT = ("duration_s", "distance_km", "J1", "J2", "J3", "J4", "E1_V2s", "E2_Wh", "E3_Wh",
         "E4_Wh", "E4_traction_Wh", "E4_regen_Wh", "friction_brake_Wh", "Wh_per_km",
         "soc_start", "speed_rmse_kmh", "speed_max_err_kmh", "saturated_s", "steps")


def slow_monitor_class():
    from ibev_energy.monitor.monitor_node import EnergyMonitor

    class SlowMonitor(EnergyMonitor):
        """The energy monitor with a slow ``plant/energy`` callback (and one stall)."""

        def __init__(self, *args, pause_at=None, kill_at=None, after_loop=None, **kwargs):
            self.pause_at, self.kill_at, self.after_loop = pause_at, kill_at, after_loop
            self.energy_taken = 0
            self.killed = Future()
            super().__init__(*args, **kwargs)

        def _make_callback(self, name, resolved, msgtype):
            inner = super()._make_callback(name, resolved, msgtype)
            if name != C.PLANT_ENERGY:
                return inner

            def slow(raw):
                if self.killed.done():
                    return
                self.energy_taken += 1
                if self.after_loop is not None and self.energy_taken == 1:
                    # takes its first step once the loop has done all of its own
                    assert self.after_loop.wait(RUN_TIMEOUT_S), "the loop did not finish"
                time.sleep(PAUSE_S if self.energy_taken == self.pause_at else DELAY_S)
                inner(raw)
                if self.energy_taken == self.kill_at:
                    self.killed.set_result(True)

            return slow

    return SlowMonitor


class Run:
    """The loop on the main thread's executor, the slow monitor on its own thread."""

    def __init__(self, base: Path, name: str, flow: bool, monitor_params=None, **monitor_kw):
        from ibev_energy.monitor import composed
        from ibev_energy.monitor.monitor_node import MonitorNodeParams

        self.run_dir = base / name
        run = composed.plan("IMK-1", str(base / "flow.csv"), "kalman", RATE_HZ, False, 0,
                            base / "linear_model.json", self.run_dir,
                            defaults=ROOT / "config" / "run_defaults.yaml")
        self.n_steps = run.n_steps
        assert run.params["plant"]["ack_window_steps"] == composed.ACK_WINDOW_STEPS == 50
        plant = {"watchdog_timeout_s": WATCHDOG_S}
        if not flow:
            plant["ack_window_steps"] = 0
        self.ctx = rclpy.Context()
        self.loop_done = threading.Event()
        if monitor_kw.pop("after_loop", False):
            monitor_kw["after_loop"] = self.loop_done
        domain, self.domain_lock = procs.hold_ros_domain()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.monitor = slow_monitor_class()(
            params=MonitorNodeParams(**{**run.params["energy_monitor"],
                                        **(monitor_params or {})}),
            context=self.ctx, **monitor_kw)
        self.nodes = composed.build_nodes(run, ["profile", "plant", "estimator", "controller"],
                                          overrides={"plant": plant}, context=self.ctx)
        self.plant = self.nodes["plant"]
        self.monitor_destroyed = False

    def _spin_monitor(self):
        ex = make_executor("events", context=self.ctx)
        ex.add_node(self.monitor)
        try:
            stop = self.monitor.killed if self.monitor.kill_at else self.monitor.done
            ex.spin_until_future_complete(stop, timeout_sec=RUN_TIMEOUT_S)
        finally:
            ex.shutdown()
        if self.monitor.kill_at:
            self.monitor.destroy_node()  # gone mid-run: its publishers with it
            self.monitor_destroyed = True

    def go(self):
        t0 = time.monotonic()
        thread = threading.Thread(target=self._spin_monitor, daemon=True)
        thread.start()
        ex = make_executor("events", context=self.ctx)
        try:
            for node in self.nodes.values():
                ex.add_node(node)
            self.finished = spin_nodes(list(self.nodes.values()), ex, timeout_s=RUN_TIMEOUT_S)
            self.loop_done.set()
            self.loop_s = time.monotonic() - t0
            thread.join(timeout=RUN_TIMEOUT_S)
            self.monitor_s = time.monotonic() - t0
            self.monitor_alive = thread.is_alive()
        finally:
            ex.shutdown()
            for node in self.nodes.values():
                node.destroy_node()
            if not self.monitor_destroyed and not self.monitor_alive:
                self.monitor.destroy_node()
            rclpy.try_shutdown(context=self.ctx)
            self.domain_lock.close()
        self.failures = {n: node.failure for n, node in self.nodes.items() if node.failure}
        self.report = json.loads((self.run_dir / "report.json").read_text())
        print(f"\n{self.run_dir.name}: loop {self.loop_s:.2f} s, monitor {self.monitor_s:.2f} s, "
              f"{self.plant.flow.summary()}; acks sent {self.monitor.acks_sent}; missing "
              f"{self.report['missing_steps']} {self.report.get('missing_by_topic')}")
        return self


@pytest.fixture(scope="module")
def base(tmp_path_factory, imk1_linear_model):
    path = tmp_path_factory.mktemp("flow")
    (path / "flow.csv").write_text(CYCLE)
    shutil.copy(imk1_linear_model, path / "linear_model.json")
    return path


@pytest.fixture(scope="module")
def offline(base):
    from ibev_energy.offline.runner import Scenario, run_scenario
    return run_scenario(Scenario(model="IMK-1", cycle=str(base / "flow.csv"),
                                 estimator="kalman", rate_hz=RATE_HZ)).report


@pytest.fixture(scope="module")
def flow_run(base):
    return Run(base, "flow", flow=True, pause_at=PAUSE_AT).go()


@pytest.fixture(scope="module")
def noflow_run(base):
    return Run(base, "noflow", flow=False, after_loop=True).go()


def test_with_flow_control_the_slow_monitor_loses_nothing(flow_run, offline):
    r, rep = flow_run, flow_run.report
    assert r.finished and r.failures == {} and not r.monitor_alive
    assert rep["complete"] is True and rep["steps"] == r.n_steps == 600
    assert rep["missing_steps"] == 0 and rep["rejected_total"] == 0
    assert "lossless" not in rep and "loss" not in rep
    for t in C.loop_topics():
        if t.name != C.GRADE_REFERENCE:  # the cycle has no grade
            assert rep["messages"][t.name] == r.n_steps, t.name
    for key in EXACT:
        assert rep[key] == pytest.approx(offline[key], rel=1e-9, abs=1e-12), key
    # the monitor set the pace: the plant held steps for it, never more than the window
    # ahead, and the monitor's stall held one step for longer than the command watchdog
    p = r.plant
    assert p.flow.dropped is None and p.flow.holds > 0
    assert p.flow.wait_max_s > WATCHDOG_S
    assert p.watchdog.trips == 0 and p.watchdog.fault is None
    assert r.n_steps - 1 - p.flow.acked_k <= p.flow.window_steps  # the last went out on an ack
    assert r.monitor.acks_sent >= r.n_steps // 10 - 1


def test_without_flow_control_the_same_monitor_loses_steps(noflow_run, flow_run):
    r, rep = noflow_run, noflow_run.report
    assert r.finished and r.failures == {} and not r.monitor_alive
    assert r.plant.flow.window_steps == 0 and r.plant.flow.holds == 0
    # the monitor took its first step after the loop's last: 600 steps behind, far more
    # than the depth (100) of its readers' history
    assert r.monitor.energy_taken < r.n_steps
    assert rep["complete"] is True  # it reached the end ...
    assert rep["missing_steps"] > 0 and rep["lossless"] is False  # ... but lost steps
    assert f"{rep['missing_steps']} (topic, step) pair(s) never received" in rep["loss"]
    # the loop itself did the same run: the plant's books agree bit for bit
    assert {k: repr(v) for k, v in r.plant.core.energy.items()} == \
        {k: repr(v) for k, v in flow_run.plant.core.energy.items()}


def test_plant_does_not_deadlock_when_the_monitor_disappears(base, flow_run, tmp_path):
    # a run directory of its own per call (pytest --count repeats it on one module)
    r = Run(base, f"killed-{tmp_path.name}", flow=True, kill_at=KILL_AT).go()
    assert r.finished, "the loop did not finish after the monitor was destroyed"
    assert r.failures == {} and r.monitor_destroyed
    p = r.plant
    assert p.k == r.n_steps - 1  # every step, to the end of the cycle
    assert p.flow.dropped is not None and "has no publisher any more" in p.flow.dropped
    assert p.watchdog.trips == 0
    # the destroyed monitor wrote an incomplete report (its destroy_node)
    assert r.report["complete"] is False and r.report["stopped"] == "signal"
    assert KILL_AT - 1 <= r.report["last_step"] < r.n_steps - 1
    assert {k: repr(v) for k, v in p.core.energy.items()} == \
        {k: repr(v) for k, v in flow_run.plant.core.energy.items()}


# ------------------------------------------------------------------ parameters and plan
def test_flow_control_parameters_are_validated():
    from ibev_plant.node import PlantNodeParams
    assert PlantNodeParams().ack_window_steps == 0  # off for direct use
    assert PlantNodeParams(ack_window_steps=99).ack_window_steps == 99
    with pytest.raises(ValueError, match=r"ack_window_steps: 100 is out of range; accepted "
                                         r"\[0, 99\]"):
        PlantNodeParams(ack_window_steps=100)  # must stay below the QoS depth
    with pytest.raises(ValueError, match="ack_window_steps: 50 is not accepted in realtime "
                                         "mode .*accepted: 0"):
        PlantNodeParams(ack_window_steps=50, time_mode="realtime")
    with pytest.raises(ValueError, match=r"ack_timeout_s: 0.0 is out of range"):
        PlantNodeParams(ack_window_steps=50, ack_timeout_s=0.0)


def test_plan_sets_the_window_only_with_the_monitor_in_sim_mode(base, tmp_path):
    from ibev_energy.monitor import composed

    def plant_block(out, **kw):
        return composed.plan("IMK-1", str(base / "flow.csv"), "kalman", RATE_HZ, False, 0,
                             base / "linear_model.json", out, **kw).params["plant"]

    assert plant_block(tmp_path / "a")["ack_window_steps"] == 50
    assert plant_block(tmp_path / "b", monitor=False)["ack_window_steps"] == 0
    assert plant_block(tmp_path / "c", time_mode="realtime")["ack_window_steps"] == 0
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**/energy_monitor:\n  ros__parameters:\n    ack_period_steps: 60\n")
    with pytest.raises(ConfigError, match="ack_period_steps 60 exceeds the plant's "
                                                   "flow-control window ack_window_steps 50; "
                                                   "accepted: 1 to 50"):
        plant_block(tmp_path / "d", overrides=bad)
    bad.write_text("/**/plant:\n  ros__parameters:\n    ack_window_steps: 0\n")
    with pytest.raises(ConfigError, match="plant.ack_window_steps: set by "
                                                   "run_cycle.sh"):
        plant_block(tmp_path / "e", overrides=bad)


@pytest.mark.parametrize("mode,depth,expected", [("sim", 0, 100), ("realtime", 0, 1000),
                                                 ("realtime", 300, 300)])
def test_monitor_history_depth_by_mode(tmp_path, mode, depth, expected):
    from ibev_energy.monitor.monitor_node import EnergyMonitor, MonitorNodeParams
    ctx = rclpy.Context()
    domain, lock = procs.hold_ros_domain()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        mon = EnergyMonitor(params=MonitorNodeParams(run_dir=str(tmp_path), time_mode=mode,
                                                     queue_depth=depth), context=ctx)
        depths = {s.topic_name: s.qos_profile.depth for s in mon.subs}
        latched = ("/" + C.PROFILE_END, "/" + C.PLANT_START, "/" + C.INPUT_COUNTS)
        assert {t: d for t, d in depths.items() if t not in latched} == \
            {"/" + t.name: expected for t in C.loop_topics()}
        # the latched end, start and input counters keep the contract's QoS
        assert [depths[t] for t in latched] == [1, 1, C.RECORDS_QOS.depth]
        assert (mon.pub_ack is not None) == (mode == "sim")  # acks only in sim mode
        mon.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
        lock.close()


def test_the_monitor_offers_its_ack_only_once_the_awaited_writers_are_matched(tmp_path):
    """A sample sent before a volatile reader has matched its writer is never delivered, so
    in sim mode the monitor offers energy/ack (which the plant's start waits for) only once
    each awaited topic has a matched writer; the planner awaits the run's loop topics."""
    from ibev_energy.monitor import composed
    from ibev_energy.monitor.monitor_node import EnergyMonitor, MonitorNodeParams
    from geometry_msgs.msg import Vector3Stamped  # control/command's type
    from rclpy.node import Node

    run = composed.plan("IMK-1", "flat", "kalman_im", RATE_HZ, False, 0,
                        tmp_path / "linear_model.json", tmp_path / "run",
                        defaults=ROOT / "config" / "run_defaults.yaml")
    awaited = run.params["energy_monitor"]["await_publishers"].split(",")
    assert awaited == [t.name for t in C.loop_topics() if t.name != C.GRADE_REFERENCE]
    rt = composed.plan("IMK-1", "flat", "kalman_im", RATE_HZ, False, 0,
                       tmp_path / "linear_model2.json", tmp_path / "run2", time_mode="realtime",
                       defaults=ROOT / "config" / "run_defaults.yaml")
    assert rt.params["energy_monitor"]["await_publishers"] == ""  # realtime: no ack at all

    ctx = rclpy.Context()
    domain, lock = procs.hold_ros_domain()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        with pytest.raises(ValueError,
                           match="await_publishers: plant/nope: not a recorded topic"):
            EnergyMonitor(params=MonitorNodeParams(run_dir=str(tmp_path / "bad"),
                                                   await_publishers="plant/nope"), context=ctx)
        mon = EnergyMonitor(params=MonitorNodeParams(
            run_dir=str(tmp_path / "mon"), await_publishers="control/command"), context=ctx)
        other = Node("writer", context=ctx)
        ex = make_executor(context=ctx)
        ex.add_node(mon)
        ex.add_node(other)

        def spin_for(seconds):
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                ex.spin_once(timeout_sec=0.05)

        spin_for(1.0)
        assert mon.pub_ack is None  # no writer of control/command yet: no ack offered
        other.create_publisher(Vector3Stamped, C.COMMAND, 10)
        t_end = time.monotonic() + 30.0
        while mon.pub_ack is None and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        assert mon.pub_ack is not None
        mon.destroy_node()
        other.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
        lock.close()
