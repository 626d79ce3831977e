"""energy_monitor node end to end: live report == bag analysis, counts, bad input, signals.

The monitor is spun in-process (own context, domain ids 170-199, LOCALHOST) against a
player node written here that publishes the synthetic run of
``ibev_energy.monitor.monitor_synth`` step by step, waiting (with timeouts) until the monitor has
taken each step: no bare sleeps. The signal tests run the real console script.
"""

import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import rclpy  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402

from ibev_energy.monitor import analyse  # noqa: E402
from ibev_energy.monitor import bag as bagio  # noqa: E402
from ibev_energy.monitor.monitor_node import (  # noqa: E402
    EnergyMonitor, MonitorNodeParams, _msg_class)
from ibev_energy.monitor.monitor_synth import SynthSpec, step_messages  # noqa: E402
from ibev_msgs_py import contract, convert, procs  # noqa: E402
from ibev_msgs_py.ros import topic_qos  # noqa: E402

pytestmark = pytest.mark.ros
VENV_BIN = Path(sys.executable).parent


class Harness:
    """A context, the monitor and a player node on one executor."""

    def __init__(self, domain_id, run_dir, namespace="/", **params):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        from rclpy.executors import SingleThreadedExecutor

        self.ex = SingleThreadedExecutor(context=self.ctx)
        p = dict(run_dir=str(run_dir), model="synthetic", estimator="kalman",
                 publish_period_s=0.2, flush_period_s=0.2)
        p.update(params)
        self.mon = EnergyMonitor(params=MonitorNodeParams(**p), context=self.ctx,
                                 namespace=namespace)
        self.player = rclpy.create_node("player", context=self.ctx, namespace=namespace)
        self.pubs = {name: self.player.create_publisher(_msg_class(t), name, topic_qos(name))
                     for name, t in bagio.recorded_topics() if name != contract.ENERGY_INDICES}
        self.indices = []
        from diagnostic_msgs.msg import DiagnosticArray

        self.player.create_subscription(DiagnosticArray, contract.ENERGY_INDICES,
                                        self.indices.append, topic_qos(contract.ENERGY_INDICES))
        self.ex.add_node(self.mon)
        self.ex.add_node(self.player)
        self.wait(lambda: all(p.get_subscription_count() >= 1 for p in self.pubs.values()),
                  "monitor subscriptions matched")

    def wait(self, cond, what, timeout_s=300.0):
        t_end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > t_end:
                raise AssertionError(f"timeout waiting for {what}")
            self.ex.spin_once(timeout_sec=0.01)

    def received(self):
        return sum(self.mon.core.accepted.values()) + self.mon.core.counters()["rejected_total"]

    def play(self, messages):
        """Publish (topic, msg) pairs, waiting until the monitor took each one."""
        for topic, msg in messages:
            want = self.received() + 1
            self.pubs[topic].publish(msg)
            if topic == contract.PROFILE_END:
                self.wait(lambda: self.mon.core.end_k is not None, "reference/end")
            elif topic == contract.PLANT_START:
                continue  # no count moves (sim: the origin is 0 already); latched anyway
            elif topic == contract.INPUT_COUNTS:
                node = msg.status[0].name
                self.wait(lambda: node in self.mon.core.input_records or self.mon.done.done(),
                          topic)
            else:
                self.wait(lambda: self.received() >= want or self.mon.done.done(), topic)

    def close(self):
        for n in (self.mon, self.player):
            n.destroy_node()
        self.ex.shutdown()
        rclpy.try_shutdown(context=self.ctx)


def all_messages(spec):
    for k in range(spec.n_steps):
        yield from step_messages(spec, k)


def comparable(rep):
    return {k: v for k, v in rep.items() if k not in ("bag_reader", "bag_truncated")}


@pytest.mark.parametrize("namespace", ["/", "/car1"])
def test_live_report_equals_bag_analysis(tmp_path, ros_domain, namespace):
    spec = SynthSpec(n_steps=120)
    h = Harness(ros_domain, tmp_path, namespace=namespace)
    try:
        h.play(all_messages(spec))
        h.wait(lambda: h.mon.done.done(), "monitor done")
        assert h.mon.done.result() is True
    finally:
        h.close()
    rep = json.loads((tmp_path / "report.json").read_text())
    for key, value in spec.expected().items():
        assert rep[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
    assert rep["complete"] is True and rep["energy_source"] == "plant"
    assert rep["missing_steps"] == 0 and rep["duplicate_steps"] == 0 and rep["rejected"] == {}
    assert rep["estimator"] == "kalman" and rep["cycle"] == "synthetic"

    # bag: rosbag2 v9 + mcap; per-topic counts == steps with rosbags and with mcap
    bag = tmp_path / "bag"
    with Reader(bag) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
    with open(next(bag.glob("*.mcap")), "rb") as f:
        mcounts = {}
        for _, ch, _ in make_reader(f).iter_messages():
            mcounts[ch.topic] = mcounts.get(ch.topic, 0) + 1
    for t in contract.loop_topics():
        name = bagio.resolve(namespace, t.name)
        want = 0 if t.name == contract.GRADE_REFERENCE else spec.n_steps
        assert counts[name] == want and mcounts.get(name, 0) == want, name
    assert counts[bagio.resolve(namespace, contract.ENERGY_INDICES)] >= 1

    # ibev-analyse on the bag alone reproduces report.json, field for field
    again = json.loads(analyse.dumps(analyse.analyse_bag(bag)[0]))
    assert comparable(again) == rep


@pytest.mark.parametrize("late", ["after_the_end", "never"])
def test_the_last_estimate_after_the_final_books_is_awaited(tmp_path, ros_domain, late):
    """DDS does not order topics: the last estimate can come after the final plant/energy.
    The monitor waits for it (bounded by END_GRACE_S); one that never comes is counted."""
    from ibev_energy.monitor.monitor_node import END_GRACE_S
    spec = SynthSpec(n_steps=60)
    msgs = list(all_messages(spec))
    last_ns = (spec.n_steps - 1) * spec.dt_ns
    i = next(i for i, (tp, m) in enumerate(msgs)
             if tp == contract.ESTIMATE and convert.stamp_of(m) == last_ns)
    straggler = msgs.pop(i)
    h = Harness(ros_domain, tmp_path)
    try:
        h.play(msgs)
        assert not h.mon.done.done()  # the end is here, the last estimate is not
        t0 = time.monotonic()
        if late == "after_the_end":
            h.play([straggler])
        h.wait(lambda: h.mon.done.done(), "monitor done")
        waited_s = time.monotonic() - t0
    finally:
        h.close()
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["complete"] is True and rep["steps"] == spec.n_steps
    if late == "after_the_end":
        assert rep["missing_steps"] == 0 and "lossless" not in rep
        assert rep["messages"][contract.ESTIMATE] == spec.n_steps
    else:
        assert rep["missing_by_topic"] == {contract.ESTIMATE: 1} and rep["lossless"] is False
        assert waited_s >= END_GRACE_S


@pytest.mark.parametrize("late", ["before_the_end", "after_the_end", "never"])
def test_the_nodes_input_counts_are_awaited_and_recorded(tmp_path, ros_domain, late):
    """The end of a run waits (bounded by END_GRACE_S) for the input counters of every node
    in ``input_nodes``; they go into the report and the bag, and a node whose record never
    came is named."""
    from ibev_energy.monitor.monitor_node import END_GRACE_S
    spec = SynthSpec(n_steps=60)
    plant = convert.input_counts_to_msg({"node": "/plant", "rejected_total": 1,
                                         "rejected": {contract.COMMAND: {"nonfinite": 1}}})
    ctl = convert.input_counts_to_msg({"node": "/controller", "rejected": {},
                                       "rejected_total": 0, "dropped": {contract.ESTIMATE: 2}})
    msgs = [(contract.INPUT_COUNTS, plant)] + list(all_messages(spec))
    h = Harness(ros_domain, tmp_path, input_nodes="plant, controller")
    try:
        if late == "before_the_end":
            msgs.insert(1, (contract.INPUT_COUNTS, ctl))
        h.play(msgs)
        t0 = time.monotonic()
        if late == "after_the_end":
            assert not h.mon.done.done()  # every step is in, the controller's record is not
            h.play([(contract.INPUT_COUNTS, ctl)])
        h.wait(lambda: h.mon.done.done(), "monitor done")
        waited_s = time.monotonic() - t0
    finally:
        h.close()
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["complete"] is True and rep["missing_steps"] == 0
    assert rep["input_rejections_total"] == 1 and rep["input_rejections_malformed"] == 0
    if late == "never":
        assert rep["input_rejections"] == {"/plant": {contract.COMMAND: {"nonfinite": 1}}}
        assert rep["input_counts_missing"] == ["/controller"] and rep["input_dropped"] == {}
        assert waited_s >= END_GRACE_S
    else:
        assert rep["input_rejections"] == {"/controller": {},
                                           "/plant": {contract.COMMAND: {"nonfinite": 1}}}
        assert rep["input_counts_missing"] == []
        assert rep["input_dropped"] == {"/controller": {contract.ESTIMATE: 2}}
    # the bag carries the records: ibev-analyse gives the same fields
    again = json.loads(analyse.dumps(analyse.analyse_bag(tmp_path / "bag")[0]))
    assert comparable(again) == rep


def test_bad_messages_counted_live_and_in_bag(tmp_path, ros_domain):
    spec = SynthSpec(n_steps=60)
    dt = spec.dt_ns
    msgs = []
    for topic, msg in all_messages(spec):
        msgs.append((topic, msg))
        t = convert.stamp_of(msg) if topic not in (contract.CLOCK,) else -1
        if topic == contract.MOTOR and t == 10 * dt:
            msgs.append((topic, msg))  # duplicate
        if topic == contract.MOTOR and t == 20 * dt:
            msgs.append((topic, convert.motor_to_msg(21 * dt, math.nan, 1.0, 72.0)))
        if topic == contract.VEHICLE_SPEED and t == 30 * dt:
            msgs.append((topic, convert.speed_to_msg(31 * dt, 1e9)))
        if topic == contract.JOINT_STATES and t == 40 * dt:
            msgs.append((topic, convert.joint_states_to_msg(41 * dt, ["motor", "tail"],
                                                            [0, 0], [1, 1], [0, 0])))
    h = Harness(ros_domain, tmp_path, warn_quiet_s=100.0)
    try:
        h.play(msgs)
        h.wait(lambda: h.mon.done.done(), "monitor done")
        h.wait(lambda: len(h.indices) >= 1, "energy/indices published")
    finally:
        h.close()
    # four rejections within warn_quiet_s: one burst, one warning, three only counted
    assert h.mon._rejections == 4 and h.mon.throttle.suppressed == 3
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["rejected"] == {"plant/joint_states": {"unknown_joint": 1},
                               "plant/motor": {"duplicate": 1, "nonfinite": 1},
                               "plant/vehicle_speed": {"range": 1}}
    assert rep["duplicate_steps"] == 1 and rep["missing_steps"] == 0
    clean = spec.expected()
    assert rep["E3_Wh"] == pytest.approx(clean["E3_Wh"], rel=1e-12)
    assert rep["speed_rmse_kmh"] == pytest.approx(clean["speed_rmse_kmh"], rel=1e-12)
    assert comparable(json.loads(analyse.dumps(analyse.analyse_bag(tmp_path / "bag")[0]))) == rep
    _, values = convert.indices_from_msg(h.indices[-1])
    assert "E4_Wh" in values and "missing_steps" in values


def test_stop_before_end_writes_incomplete_report(tmp_path, ros_domain):
    spec = SynthSpec(n_steps=100)
    h = Harness(ros_domain, tmp_path)
    try:
        msgs = list(all_messages(spec))
        h.play(msgs[: len(msgs) // 2])
    finally:
        h.close()  # destroy_node: what run_nodes does after SIGINT/SIGTERM
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["complete"] is False and rep["stopped"] == "signal"
    assert 0 < rep["last_step"] < spec.n_steps - 1 and rep["steps"] == rep["last_step"] + 1
    counts = bagio.topic_counts(tmp_path / "bag")
    assert counts["/control/command"] == rep["steps"]


def test_a_missing_run_directory_is_created(tmp_path, ros_domain):
    run = tmp_path / "runs" / "car"
    h = Harness(ros_domain, run)
    h.close()
    assert (run / "bag" / "metadata.yaml").exists() and (run / "report.json").exists()


@pytest.mark.parametrize("kwargs,match", [
    (dict(bag_name="../escape"), "bag_name"),
    (dict(report_name="/tmp/x.json"), "report_name"),
    (dict(run_dir="/proc/version"), "run_dir: '/proc/version' exists and is not a directory"),
    (dict(run_dir=""), "run_dir"),
    (dict(rate_hz=0.0), "rate_hz"),
])
def test_parameters_rejected(tmp_path, kwargs, match):
    p = dict(run_dir=str(tmp_path))
    p.update(kwargs)
    with pytest.raises(ValueError, match=match):
        MonitorNodeParams(**p)


def _flushed_steps(bag) -> int:
    """Steps of the part of a live monitor's bag on disk (its flushed chunks)."""
    try:
        return int(analyse.analyse_bag(bag)[0]["steps"])
    except Exception:  # noqa: BLE001 - no chunk on disk yet
        return 0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_signals_on_the_console_script(tmp_path, sig, ros_domain, ros_env):
    """The real ``energy_monitor`` process: SIGINT/SIGTERM -> report complete=false, bag
    closed, exit 0; SIGKILL -> no report, bag readable up to its last flushed chunk."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    proc = procs.Child(
        [VENV_BIN / "energy_monitor", "--ros-args", "-p", f"run_dir:={run_dir}",
         "-p", "flush_period_s:=0.1", "-p", "publish_period_s:=0.1", "-p", "model:=synthetic"],
        env=ros_env(), log_dir=tmp_path, name="monitor", merge_stderr=True)
    log_path = proc.out_path
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    node = rclpy.create_node("player", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spec = SynthSpec(n_steps=1000)
    pubs = {name: node.create_publisher(_msg_class(t), name, topic_qos(name))
            for name, t in bagio.recorded_topics() if name != contract.ENERGY_INDICES}
    seen = []
    node.create_subscription(DiagnosticArray, contract.ENERGY_INDICES,
                             lambda m: seen.append(convert.indices_from_msg(m)[1]),
                             topic_qos(contract.ENERGY_INDICES))

    def wait(cond, what, timeout_s=300.0):
        t_end = time.monotonic() + timeout_s
        while not cond():
            assert proc.running(), f"monitor exited early: {proc.describe()}"
            assert time.monotonic() < t_end, f"timeout waiting for {what}"
            ex.spin_once(timeout_sec=0.05)

    n_sent = 40
    try:
        wait(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()),
             "monitor subscriptions matched")
        n_msgs = 0
        for k in range(n_sent):
            for topic, msg in step_messages(spec, k):
                pubs[topic].publish(msg)
                n_msgs += topic != contract.PLANT_START  # the start counts as no message
            ex.spin_once(timeout_sec=0.001)
        wait(lambda: seen and seen[-1]["messages_total"] >= n_msgs, "monitor took every message")
        n_seen = len(seen)
        wait(lambda: len(seen) >= n_seen + 2, "two more indices periods")
        if sig == signal.SIGKILL:  # what the kill may cost is what was not flushed yet
            wait(lambda: _flushed_steps(run_dir / "bag") >= n_sent, "every step flushed")
        proc.signal(sig)
        rc = proc.wait(120.0)
    finally:
        proc.stop()
        node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
    log = log_path.read_text()
    bag = run_dir / "bag"
    if sig == signal.SIGKILL:
        assert rc == -signal.SIGKILL
        assert not (run_dir / "report.json").exists() and not bagio.is_closed(bag)
        rep, _ = analyse.analyse_bag(bag)
        assert rep["bag_reader"] == "mcap-stream"
        assert rep["steps"] == n_sent and rep["missing_steps"] == 0, log
        assert rep["complete"] is False
        return
    assert rc == 0, log
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["complete"] is False and rep["stopped"] == "signal", log
    assert rep["last_step"] == n_sent - 1 and rep["steps"] == n_sent
    assert rep["E4_Wh"] == pytest.approx(spec.plant_energy(n_sent)["E4_J"] / 3600.0, rel=1e-12)
    assert bagio.is_closed(bag)
    assert bagio.topic_counts(bag)["/control/command"] == n_sent
    assert bagio.topic_counts(bag, "mcap")["/control/command"] == n_sent
