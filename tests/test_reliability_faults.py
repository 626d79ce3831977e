"""Faults during a run and interrupts, nothing lost.

* the safe command (coast) of the plant's watchdog, on the pure core: the motor current
  decays to zero without turning into a braking current, no friction brake;
* the plant watchdog in-process: sim (safe step, then the run ends as a fault) and realtime
  (keeps coasting, back under control when commands return); the controller never commands
  without a state and warns once;
* scripts/run_cycle.sh --mode processes on a 40 s cycle, a node SIGKILLed once the monitor's
  live indices prove the run has progressed and the monitor is frozen (SIGSTOP: the plant
  then holds within its ack window, so the run cannot end before the test has acted): the controller, the estimator, the energy monitor; and
  SIGINT / SIGTERM to run_cycle.sh itself. Each: exit status, the one watchdog warning,
  report.json (complete false, faults / interrupted, last_step < planned), the bag opens
  with rosbags and its counts match last_step, no child left alive.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from ibev_msgs_py import procs

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "run_cycle.sh"
N_STEPS = 4000  # the 40 s cycle below at 100 Hz
N_STEPS_LONG = 60000  # the 600 s one
#: A 40 s cycle takes 5-20 s here; deadlines for a machine five times slower.
RUN_TIMEOUT_S = 600.0
SAFE_WARNING = "applying the safe command (coast)"
STATE_WARNING = "not commanding (the controller never commands without a state)"


# --------------------------------------------------------------------- safe command, no ROS
@pytest.mark.parametrize("model", ["IMK-1", "IMK-4", "SMK-2"])
def test_safe_command_coasts_current_decays_without_braking(model):
    """u_c = COAST_U_C switches the drive off: i_m -> 0 monotonically, never a braking
    current, no friction brake, at most the winding's magnetic energy goes back to the
    battery; a near-zero duty instead shorts the motor and brakes (the wrong choice)."""
    from ibev_plant.integrate import COAST_U_C, Plant
    from ibev_plant.models import make_model

    def driven():
        plant = Plant(make_model(model), dt_s=0.01)
        for _ in range(300):  # 3 s at half duty: the vehicle moves, i_m at its drive value
            plant.step(0.5)
        return plant

    plant = driven()
    i0 = plant.measure().i_m_a
    v0 = plant.measure().speed_mps
    assert i0 > 50.0 and v0 > 1.0
    l_m = plant.params.motor.l_m_h
    e0 = plant.energy
    currents = []
    for _ in range(100):  # 1 s of coasting
        plant.step(COAST_U_C)
        currents.append(plant.measure().i_m_a)
    e1 = plant.energy
    assert abs(currents[-1]) < 1e-6 * i0
    assert min(currents) >= 0.0  # the torque never reverses: no regenerative braking
    assert all(b <= a for a, b in zip(currents, currents[1:]))
    assert e1["friction_brake_J"] == e0["friction_brake_J"]
    back_j = e1["E4_regen_J"] - e0["E4_regen_J"]
    assert back_j <= 0.5 * l_m * i0 ** 2  # only the inductor's energy, no kinetic energy
    assert 0.0 < plant.measure().speed_mps < v0 + 0.5  # rolling out, not braked to a stop

    shorted = driven()
    for _ in range(100):
        shorted.step(1e-9)  # "almost zero" duty: V_m ~ 0 against the back-EMF
    assert shorted.measure().i_m_a < -1.0  # braking current: that is not a safe coast


def test_watchdog_parameters_are_validated():
    from ibev_controller.node import ControllerNodeParams
    from ibev_plant.node import PlantNodeParams

    assert PlantNodeParams().watchdog_timeout_s == 2.0
    with pytest.raises(ValueError, match=r"watchdog_timeout_s: -1.0 is out of range"):
        PlantNodeParams(watchdog_timeout_s=-1.0)
    with pytest.raises(ValueError,
                       match=r"state_timeout_s: 1000000.0 is out of range; accepted \[0.0, 3600"):
        ControllerNodeParams(linear_model_path="x.json", state_timeout_s=1e6)


def test_mark_incomplete_fields_and_minimal_report(tmp_path):
    from ibev_energy.monitor.analyse import mark_incomplete, mark_main

    rep = mark_incomplete({"last_step": 99, "E4_Wh": 1.5}, 400,
                          [("estimator", 11, 137), ("plant", 12, 3)],
                          steps_reached={"estimator/state": 99, "plant/energy": 100})
    assert rep["E4_Wh"] == 1.5 and rep["complete"] is False and rep["interrupted"] is False
    assert rep["progress_frac"] == 0.25 and rep["steps_planned"] == 400
    assert rep["faults"][0] == {"node": "estimator", "pid": 11, "exit_status": 137,
                                "signal": "SIGKILL", "detail": "killed by SIGKILL",
                                "step_reached": 99}
    assert rep["faults"][1]["signal"] is None and rep["faults"][1]["step_reached"] == 100
    assert rep["incomplete_reason"].endswith("(reached step 99 of 400)") and "fault" not in rep
    # no report at all (e.g. every node failed at start-up): a minimal one, via the CLI
    assert mark_main([str(tmp_path), "--steps-planned", "10", "--interrupted", "SIGTERM"]) == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["last_step"] == -1 and rep["progress_frac"] == 0.0
    assert rep["interrupted"] is True and rep["interrupt_signal"] == "SIGTERM"
    with pytest.raises(ValueError, match=r"steps_planned: 0; accepted: an integer > 0"):
        mark_incomplete(None, 0)
    with pytest.raises(SystemExit):
        mark_main([str(tmp_path), "--steps-planned", "10", "--fault", "plant-3"])


# --------------------------------------------------------------------- nodes in-process
class CoastRecorder:
    """Stand-in plant core that records the duty of every step."""

    state_names = ("v_mps",)
    output_kind = "speed"

    def __init__(self):
        self.applied = []
        self.energy = {"E4_J": 0.0}

    def measure(self):
        return SimpleNamespace(y=0.0, omega_m_radps=0.0, omega_w_radps=0.0, torque_m_nm=0.0,
                               i_m_a=0.0, v_m_v=0.0, v_b_v=72.0, i_b_a=0.0, soc_frac=0.9,
                               temp_c=math.nan, speed_mps=0.0)

    def step(self, u, grade_frac=0.0):
        self.applied.append(float(u))
        self.energy = {"E4_J": float(len(self.applied))}

    def state_as(self, names):
        return [0.0 for _ in names]


@pytest.mark.ros
def test_plant_watchdog_sim_safe_step_then_fault(ros_nodes, spin_until):
    """sim: commands for steps 0..9, then none: step 10 is integrated with the safe command,
    its plant/energy (stamped t_11) goes out, the node ends with watchdog.fault set."""
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    from ibev_msgs_py import contract, convert
    from ibev_msgs_py.ros import make_executor, topic_qos
    from ibev_plant.integrate import COAST_U_C
    from ibev_plant.node import PlantNode, PlantNodeParams

    ctx, made = ros_nodes
    core = CoastRecorder()
    # 2 s: a test process descheduled under load must not trip it before step 10
    plant = PlantNode(core=core, params=PlantNodeParams(max_steps=1000, watchdog_timeout_s=2.0),
                      context=ctx)
    import rclpy
    drv = rclpy.create_node("driver", context=ctx)
    made += [plant, drv]
    dt_ns = plant.dt_ns
    pub = drv.create_publisher(Vector3Stamped, contract.COMMAND, topic_qos(contract.COMMAND))
    energies = []
    drv.create_subscription(JointState, contract.PLANT_ENERGY,
                            lambda m: energies.append(convert.stamp_of(m)),
                            topic_qos(contract.PLANT_ENERGY))
    answered = []

    def on_js(msg):
        k = convert.stamp_of(msg) // dt_ns
        if k < 10:
            answered.append(k)
            pub.publish(convert.command_to_msg(convert.stamp_of(msg), 0.25, 0.25, 0.0))
    drv.create_subscription(JointState, contract.JOINT_STATES, on_js,
                            topic_qos(contract.JOINT_STATES))
    ex = make_executor("single", context=ctx)
    ex.add_node(plant)
    ex.add_node(drv)
    spin_until(ex, plant.done.done, "the watchdog to end the plant")
    spin_until(ex, lambda: len(energies) >= 11, "the safe step's plant/energy")
    ex.shutdown()
    assert plant.failure is None and plant.watchdog.fault is not None
    assert "after step 10" in plant.watchdog.fault and plant.watchdog.trips == 1
    assert answered == list(range(10))
    assert core.applied == [0.25] * 10 + [COAST_U_C]
    assert energies[-1] == 11 * dt_ns


@pytest.mark.ros
def test_plant_watchdog_realtime_coasts_then_recovers(ros_nodes, spin_until):
    """realtime: after the first valid command, a gap longer than the timeout makes every
    tick apply the safe command (one trip); the next valid command restores control."""
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    from ibev_msgs_py import contract, convert
    from ibev_msgs_py.ros import make_executor, topic_qos
    from ibev_plant.integrate import COAST_U_C
    from ibev_plant.node import PlantNode, PlantNodeParams

    ctx, made = ros_nodes
    core = CoastRecorder()
    plant = PlantNode(core=core, params=PlantNodeParams(time_mode="realtime", rate_hz=50.0,
                                                        watchdog_timeout_s=1.0), context=ctx)
    import rclpy
    drv = rclpy.create_node("driver", context=ctx)
    made += [plant, drv]
    pub = drv.create_publisher(Vector3Stamped, contract.COMMAND, topic_qos(contract.COMMAND))
    samples = []  # stamps of the plant's samples: a command answers the latest one
    drv.create_subscription(JointState, contract.JOINT_STATES,
                            lambda m: samples.append(convert.stamp_of(m)),
                            topic_qos(contract.JOINT_STATES))
    ex = make_executor("single", context=ctx)
    ex.add_node(plant)
    ex.add_node(drv)

    def send(u):
        pub.publish(convert.command_to_msg(samples[-1], u, u, 0.0))

    spin_until(ex, lambda: samples, "the plant's first sample")
    assert plant.watchdog.trips == 0
    send(0.4)
    spin_until(ex, lambda: core.applied and core.applied[-1] == 0.4, "the command applied")
    spin_until(ex, lambda: plant.watchdog.tripped, "the watchdog trip")
    n_trip = len(core.applied)
    spin_until(ex, lambda: len(core.applied) >= n_trip + 5, "five coasting ticks")
    assert core.applied[n_trip:n_trip + 5] == [COAST_U_C] * 5
    send(0.7)
    spin_until(ex, lambda: core.applied[-1] == 0.7, "control again")
    ex.shutdown()
    assert not plant.watchdog.tripped and plant.watchdog.trips == 1
    assert plant.watchdog.fault is None and not plant.done.done()  # realtime keeps running


@pytest.mark.ros
def test_controller_never_commands_without_state_and_warns_once(ros_nodes, spin_until):
    """Realtime (references keep arriving; in sim only one can be pending, covered by the
    estimator-killed run below): one warning, no command, commands again with a state."""
    from geometry_msgs.msg import TwistStamped, Vector3Stamped
    from sensor_msgs.msg import JointState

    from ibev_controller.node import ControllerNode, ControllerNodeParams
    from ibev_msgs_py import contract, convert
    from ibev_msgs_py.ros import make_executor, publish_start, topic_qos

    class Law:
        def step(self, x_hat, r):
            return 0.1

    ctx, made = ros_nodes
    ctl = ControllerNode(core=Law(), state_names=("v_mps",), speed_to_output=8.0,
                         params=ControllerNodeParams(linear_model_path="-", state_timeout_s=0.3,
                                                     time_mode="realtime",
                                                     expected_subscribers=1), context=ctx)
    import rclpy
    drv = rclpy.create_node("driver", context=ctx)
    made += [ctl, drv]
    drv.start_pub = publish_start(drv, 0)  # the start protocol: step 0 at stamp 0
    pub_state = drv.create_publisher(JointState, contract.ESTIMATE, topic_qos(contract.ESTIMATE))
    pub_ref = drv.create_publisher(TwistStamped, contract.SPEED_REFERENCE,
                                   topic_qos(contract.SPEED_REFERENCE))
    cmds = []
    drv.create_subscription(Vector3Stamped, contract.COMMAND,
                            lambda m: cmds.append(convert.stamp_of(m)),
                            topic_qos(contract.COMMAND))
    ex = make_executor("single", context=ctx)
    ex.add_node(ctl)
    ex.add_node(drv)
    dt_ns = ctl.params.dt_ns
    k = [0]

    def send_ref():
        pub_ref.publish(convert.speed_to_msg(k[0] * dt_ns, 5.0))
        k[0] += 1

    spin_until(ex, lambda: ctl.armed, "the controller armed")
    spin_until(ex, lambda: ctl.state_timeouts == 1, "the state-timeout warning", each=send_ref)
    n_after = k[0] + 50
    spin_until(ex, lambda: k[0] >= n_after, "50 more references", each=send_ref)
    assert ctl.state_timeouts == 1 and ctl.state_timed_out  # one warning, however long
    assert cmds == [] and ctl.steps == 0  # no state, no command
    last = (k[0] - 1) * dt_ns
    pub_state.publish(convert.labelled_to_msg(last, ["v_mps"], np.array([1.0])))
    spin_until(ex, lambda: cmds, "the command once a state came")
    ex.shutdown()
    assert cmds == [last] and not ctl.state_timed_out and ctl.state_timeouts == 1


@pytest.mark.ros
def test_controller_does_not_time_out_on_references_older_than_a_state_it_holds(ros_nodes,
                                                                               spin_until):
    """DDS delivers each topic on its own: under load a state can come while the references
    of the steps before it are still arriving. Those references wait for nothing (their
    states will not come after a newer one), so no state-timeout warning, however long;
    step 20 is commanded once its reference comes. A reference newer than every state held
    then does time out (the check is live). Inputs go straight to the node's handlers, so
    no delivery timing is involved."""
    import time

    from geometry_msgs.msg import TwistStamped, Vector3Stamped
    from sensor_msgs.msg import JointState

    from ibev_controller.node import ControllerNode, ControllerNodeParams
    from ibev_msgs_py import contract
    from ibev_msgs_py.ros import make_executor, publish_start, topic_qos

    class Law:
        def step(self, x_hat, r):
            return 0.1

    ctx, made = ros_nodes
    timeout_s = 0.3
    ctl = ControllerNode(core=Law(), state_names=("v_mps",), speed_to_output=8.0,
                         params=ControllerNodeParams(linear_model_path="-",
                                                     state_timeout_s=timeout_s,
                                                     time_mode="realtime",
                                                     expected_subscribers=1), context=ctx)
    import rclpy
    drv = rclpy.create_node("driver", context=ctx)
    made += [ctl, drv]
    drv.start_pub = publish_start(drv, 0)
    # the publishers and the subscriber the node waits for before it arms
    drv.create_publisher(JointState, contract.ESTIMATE, topic_qos(contract.ESTIMATE))
    drv.create_publisher(TwistStamped, contract.SPEED_REFERENCE,
                         topic_qos(contract.SPEED_REFERENCE))
    drv.create_subscription(Vector3Stamped, contract.COMMAND, lambda m: None,
                            topic_qos(contract.COMMAND))
    checks = []
    check = ctl._check_state_timeout

    def counted_check():  # the steady timer made at arming calls this
        check()
        checks.append(time.monotonic())

    ctl._check_state_timeout = counted_check
    ex = make_executor("single", context=ctx)
    ex.add_node(ctl)
    ex.add_node(drv)
    spin_until(ex, lambda: ctl.armed, "the controller armed")
    dt_ns = ctl.params.dt_ns
    ctl._on_state(20 * dt_ns, {"v_mps": 1.0})
    for j in range(20):
        ctl._on_reference(j * dt_ns, {"speed_mps": 5.0})
    held_s = time.monotonic()
    spin_until(ex, lambda: sum(t - held_s > 3.0 * timeout_s for t in checks) >= 3,
               "three timeout checks well past the timeout")
    assert ctl.state_timeouts == 0 and not ctl.state_timed_out and ctl.steps == 0
    ctl._on_reference(20 * dt_ns, {"speed_mps": 5.0})
    assert ctl.steps == 1 and ctl.last_stamp == 20 * dt_ns
    assert ctl.input_summary().get("waiting") is None  # nothing held beyond step 20
    ctl._on_reference(21 * dt_ns, {"speed_mps": 5.0})  # waits for a state that does not come
    spin_until(ex, lambda: ctl.state_timeouts == 1, "the warning for a reference that waits")
    ex.shutdown()
    assert ctl.state_timed_out and ctl.steps == 1
    # a cut-short run's input record says where the controller stood
    assert ctl.input_summary()["waiting"] == {
        "armed": True, "stamp_ns": 21 * dt_ns, "has": [contract.SPEED_REFERENCE],
        "waits_for": [contract.ESTIMATE]}


# --------------------------------------------------------------------- run_cycle.sh
@pytest.fixture(scope="module")
def cycle_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("cycle") / "fault40.csv"
    path.write_text("# fault tests: ramp to 50 km/h in 10 s, hold to 40 s\n"
                    "time_s,speed_kmh\n0,0\n10,50\n40,50\n")
    return path


@pytest.fixture(scope="module")
def long_cycle_csv(tmp_path_factory):
    """For a run that cannot be held by freezing its monitor (composed: one process), a
    cycle of N_STEPS_LONG steps: minutes of work, killed after a few seconds."""
    path = tmp_path_factory.mktemp("cycle") / "fault600.csv"
    path.write_text("# fault tests: ramp to 50 km/h in 10 s, hold to 600 s\n"
                    "time_s,speed_kmh\n0,0\n10,50\n600,50\n")
    return path


class Run:
    """One scripts/run_cycle.sh --mode processes in the background."""

    def __init__(self, tmp_path, cycle, env, mode="processes", plots=False):
        self.out = tmp_path / "run"
        self.plots = plots  # the tests of the report paths that draw them ask for plots
        # output to a file (a pipe would tie the test to every process holding it), the
        # script and its nodes in a process group of their own
        self.child = procs.Child(["bash", SCRIPT, "--mode", mode, "--cycle", cycle,
                                  "--out", self.out] + ([] if plots else ["--no-plots"]),
                                 env=env, log_dir=tmp_path, name="stdout",
                                 merge_stderr=True, extra_logs=[self.out / "run.log"])
        self.proc = self.child.proc
        self.stdout = self.child.out_path
        self.domain = int(env["ROS_DOMAIN_ID"])

    def wait_progress(self, steps=200, timeout_s=RUN_TIMEOUT_S) -> int:
        """Wait until the monitor's live ``energy/indices`` count ``steps`` steps (read on
        the run's own domain; a partly written bag is no progress signal)."""
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor

        from ibev_msgs_py import contract, convert
        from ibev_msgs_py.ros import topic_qos
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=self.domain)
        node = rclpy.create_node("progress", context=ctx)
        try:
            seen = []
            node.create_subscription(DiagnosticArray, contract.ENERGY_INDICES,
                                     lambda m: seen.append(convert.indices_from_msg(m)[1]),
                                     topic_qos(contract.ENERGY_INDICES))
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            t_end = time.monotonic() + timeout_s
            while not (seen and int(seen[-1]["steps"]) >= steps):
                assert self.proc.poll() is None, self.child.describe()
                assert time.monotonic() < t_end, f"no progress: {seen[-1:]}"
                ex.spin_once(timeout_sec=0.05)
            ex.shutdown()
            return int(seen[-1]["steps"])
        finally:
            node.destroy_node()
            rclpy.try_shutdown(context=ctx)

    def commands_in_bag(self) -> int:
        from ibev_energy.monitor import bag as bagio
        try:
            return sum(1 for topic, *_ in bagio.iter_messages(self.out / "bag")
                       if topic == "/control/command")
        except (OSError, ValueError):
            return 0  # not there yet

    def wait_bag(self, commands=1, timeout_s=RUN_TIMEOUT_S) -> int:
        """Bounded polling until the bag on disk (flushed once a second) holds ``commands``:
        for a test that kills the recorder and then reads what it left."""
        t_end = time.monotonic() + timeout_s
        while True:
            assert self.proc.poll() is None, self.child.describe()
            n = self.commands_in_bag()
            if n >= commands:
                return n
            assert time.monotonic() < t_end, f"no commands on disk: {n}"
            time.sleep(0.2)

    def freeze_monitor_with_data_on_disk(self, attempts=60):
        """Freeze the monitor at a moment when its bag on disk holds commands: thaw it for
        another flush period (1 s) while it does not yet."""
        for _ in range(attempts):
            self.freeze_monitor()
            if self.commands_in_bag() >= 1:
                return
            self.thaw_monitor()
            time.sleep(0.5)  # pacing the poll: the monitor flushes once a second
        raise AssertionError(f"no command on disk after {attempts} flush periods")

    def freeze_monitor(self):
        """SIGSTOP the energy monitor: the plant runs at most its ack window (50 steps)
        further, then holds, so the run cannot reach its end before the test has acted
        (a hold is not a command fault: the plant's watchdog does not run meanwhile)."""
        os.kill(self.pids()["energy_monitor"], signal.SIGSTOP)

    def thaw_monitor(self):
        os.kill(self.pids()["energy_monitor"], signal.SIGCONT)

    def pids(self):
        rows = (line.split() for line in (self.out / "pids").read_text().splitlines())
        return {name: int(pid) for name, pid in rows}

    def wait(self, timeout_s=RUN_TIMEOUT_S) -> int:
        return self.child.wait(timeout_s)  # on timeout: the group is stopped, logs shown

    def kill_all(self):
        for pid in list(self.pids().values()) + [self.proc.pid]:
            if self.alive(pid):
                os.kill(pid, signal.SIGKILL)

    def alive(self, pid) -> bool:
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            return False
        return str(self.out).encode() in cmdline or pid == self.proc.pid

    def log(self) -> str:
        return (self.out / "run.log").read_text()

    def report(self):
        return json.loads((self.out / "report.json").read_text())


@pytest.fixture
def start_run(tmp_path, cycle_csv, ros_env):
    runs = []

    def start(mode="processes", cycle=cycle_csv, plots=False):
        runs.append(Run(tmp_path, cycle, ros_env(), mode, plots))
        return runs[-1]

    yield start
    for r in runs:  # never leave a node behind, whatever failed
        r.child.stop()
        r.kill_all()


def bag_counts(out):
    from rosbags.rosbag2 import Reader
    with Reader(out / "bag") as reader:  # rosbags: the bag is closed and complete
        return {c.topic: c.msgcount for c in reader.connections}


def assert_stopped_cleanly(run):
    left = [name for name, pid in run.pids().items() if run.alive(pid)]
    assert not left, f"children still alive: {left}"


def assert_counts_match_report(run, rep, safe_step):
    counts = bag_counts(run.out)
    last = rep["last_step"]
    assert 0 < last < N_STEPS - 1 and rep["steps_planned"] == N_STEPS
    assert rep["progress_frac"] == pytest.approx((last + 1) / N_STEPS)
    assert counts["/control/command"] == rep["steps"] == last + 1
    if safe_step:  # the loop stood still: the plant published step last+1, then coasted it.
        # A SIGKILLed writer's final sample reaches each reader or not, independently:
        # +1 when its last command (or the estimate behind it) reached the plant but not the
        # recorder, -1 when it reached the recorder but not the plant (the plant then
        # coasted the step that command answered)
        assert counts["/plant/joint_states"] == counts["/plant/energy"]
        assert counts["/plant/energy"] - last in (1, 2, 3), (counts, last)
    else:  # stopped anywhere in a step: the plant may or may not have gone on to last+1
        assert last + 1 <= counts["/plant/joint_states"] <= last + 2
        assert last <= counts["/plant/energy"] <= last + 1  # energy of step k: t_{k+1}
    return counts


def assert_watchdog_fault(run, rc, killed):
    log = run.log()
    assert rc == 1, run.stdout.read_text()[-3000:]
    assert log.count(SAFE_WARNING) == 1, log[-4000:]
    assert "stopped after step" in log and "end after step" not in log
    rep = run.report()
    assert rep["complete"] is False and rep["interrupted"] is False
    # the monitor took the safe step's plant/energy, then ended by itself
    assert rep["stopped"] == "time master gone"
    faults = {f["node"]: f for f in rep["faults"]}
    assert faults[killed]["signal"] == "SIGKILL" and faults[killed]["exit_status"] == 137
    assert faults[killed]["pid"] == run.pids()[killed]
    assert faults["plant"]["exit_status"] == 3 and "safe command" in faults["plant"]["detail"]
    last = rep["last_step"]
    # the step integrated with coast: last + 1; one later if the killed node's last command
    # missed the recorder, one earlier if it reached the recorder but not the plant
    assert faults["plant"]["step_reached"] - last in (0, 1, 2)
    assert faults["plant"]["step_reached"] == bag_counts(run.out)["/plant/energy"] - 1
    assert f"{killed} (pid {run.pids()[killed]}) killed by SIGKILL" in rep["incomplete_reason"]
    assert_counts_match_report(run, rep, safe_step=True)
    assert bool(sorted((run.out / "plots").glob("*.png"))) is run.plots
    assert_stopped_cleanly(run)
    return rep


@pytest.mark.ros
@pytest.mark.slow
def test_controller_killed_plant_goes_safe_run_incomplete(start_run):
    run = start_run(plots=True)
    run.wait_progress()
    run.freeze_monitor()
    os.kill(run.pids()["controller"], signal.SIGKILL)
    run.thaw_monitor()
    rc = run.wait()
    assert_watchdog_fault(run, rc, "controller")


@pytest.mark.ros
@pytest.mark.slow
def test_estimator_killed_controller_stops_plant_goes_safe(start_run):
    run = start_run()
    run.wait_progress()
    run.freeze_monitor()
    os.kill(run.pids()["estimator"], signal.SIGKILL)
    run.thaw_monitor()
    rc = run.wait()
    rep = assert_watchdog_fault(run, rc, "estimator")
    log = run.log()
    assert log.count(STATE_WARNING) == 1, log[-4000:]
    counts = bag_counts(run.out)
    # no state, no command: every commanded step had an estimate. The estimate of the last
    # commanded step can be lost on its way to the monitor (the SIGKILLed estimator had
    # delivered it to the controller, not yet to the recorder): at most that one is missing.
    assert rep["last_step"] + 1 - counts["/estimator/state"] in (0, 1), (counts, rep)
    assert counts["/control/command"] == rep["last_step"] + 1


@pytest.mark.ros
@pytest.mark.slow
def test_energy_monitor_killed_others_finish_report_from_partial_bag(start_run):
    run = start_run(plots=True)
    run.wait_progress()
    run.freeze_monitor_with_data_on_disk()  # the others cannot finish before it is gone
    pid = run.pids()["energy_monitor"]
    os.kill(pid, signal.SIGKILL)
    rc = run.wait()
    log = run.log()
    assert rc == 1, run.stdout.read_text()[-3000:]
    assert f"end after step {N_STEPS - 1}:" in log  # the plant did the whole cycle
    for node in ("profile", "plant", "estimator", "controller"):
        assert f"[run_cycle] {node} finished" in log
    assert SAFE_WARNING not in log and STATE_WARNING not in log  # nobody was disturbed
    rep = run.report()
    assert rep["complete"] is False and "stopped" not in rep  # ibev-analyse, not the monitor
    assert rep["faults"] == [{"node": "energy_monitor", "pid": pid, "exit_status": 137,
                              "signal": "SIGKILL", "detail": "killed by SIGKILL",
                              "step_reached": rep["last_step"]}]
    assert rep["fault"].startswith(f"energy_monitor (pid {pid}) killed by SIGKILL")
    # the killed recorder's bag was copied into a closed one; the original is kept
    assert (run.out / "bag.partial").is_dir() and rep["bag_recovered"]["messages"] > 0
    assert rep["bag_reader"] == "rosbags"
    counts = bag_counts(run.out)
    last = rep["last_step"]
    assert 0 < last < N_STEPS - 1 and rep["missing_steps"] > 0
    assert counts["/control/command"] == rep["steps"] == last + 1
    assert last + 1 <= counts["/plant/joint_states"] <= last + 2
    assert sorted(p.name for p in (run.out / "plots").glob("*.png"))
    assert_stopped_cleanly(run)


@pytest.mark.ros
@pytest.mark.slow
def test_composed_process_killed_report_from_recovered_bag(start_run, long_cycle_csv):
    """--mode composed: one process; killed, the monitor in it dies too: the bag is
    recovered and the report written from it, marked incomplete."""
    run = start_run(mode="composed", cycle=long_cycle_csv)
    run.wait_progress()
    run.wait_bag()
    pid = run.pids()["composed"]
    os.kill(pid, signal.SIGKILL)
    rc = run.wait()
    assert rc == 1, run.stdout.read_text()[-3000:]
    rep = run.report()
    assert rep["complete"] is False and rep["bag_recovered"]["messages"] > 0
    assert [(f["node"], f["pid"], f["signal"]) for f in rep["faults"]] == [
        ("composed", pid, "SIGKILL")]
    counts = bag_counts(run.out)
    assert counts["/control/command"] == rep["steps"] == rep["last_step"] + 1
    assert 0 < rep["last_step"] < N_STEPS_LONG - 1
    assert_stopped_cleanly(run)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("sig,status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupting_run_cycle_stops_every_child_report_incomplete(start_run, sig, status):
    run = start_run()
    run.wait_progress()
    run.freeze_monitor()
    run.proc.send_signal(sig)
    run.thaw_monitor()  # it takes the SIGTERM run_cycle.sh sends
    rc = run.wait()
    assert rc == status, run.stdout.read_text()[-3000:]
    log = run.log()
    assert f"interrupted by {sig.name}: stopping the nodes" in log
    assert SAFE_WARNING not in log
    rep = run.report()
    assert rep["complete"] is False and rep["interrupted"] is True
    assert rep["interrupt_signal"] == sig.name and rep["faults"] == []
    assert rep["stopped"] == "signal"
    assert f"interrupted by {sig.name}" in rep["incomplete_reason"]
    assert_counts_match_report(run, rep, safe_step=False)
    assert_stopped_cleanly(run)
