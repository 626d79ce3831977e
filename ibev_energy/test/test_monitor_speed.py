"""The energy monitor node with and without the decoder from the bytes: the same report.

A live ``EnergyMonitor`` (own context and ROS domain, LOCALHOST) takes the synthetic
run with bad messages mixed in (NaN, range, unknown joint, duplicate, off-grid) and one
big-endian ``plant/state`` published as raw bytes, once with ``fast_decode`` true and once
false (every message through rosbags + ``validate.decode``). Both reports must be equal
(but for ``wall_s``), both bags must hold the same bytes, and the fast decoder must have
declined the big-endian message only (it rejects the bad values itself, as the reference). The player waits until the monitor took each message (no sleeps).
"""

import json
import math
import os
import time

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import rclpy  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

from ibev_energy.monitor import bag as bagio  # noqa: E402
from ibev_energy.monitor.monitor_node import (  # noqa: E402
    EnergyMonitor, MonitorNodeParams, _msg_class)
from ibev_energy.monitor.monitor_synth import SynthSpec, step_messages  # noqa: E402
from ibev_msgs_py import contract, convert, procs  # noqa: E402
from ibev_msgs_py.ros import topic_qos  # noqa: E402

pytestmark = pytest.mark.ros


def _big_endian(msg, topic):
    msgtype = contract.topic(topic).msg_type
    obj = bagio.deserialize(serialize_message(msg), msgtype)
    return bytes(bagio.typestore().serialize_cdr(obj, msgtype, little_endian=False))


def messages(spec):
    """The synthetic run with extra bad messages and one big-endian message."""
    dt = spec.dt_ns
    for k in range(spec.n_steps):
        t = contract.stamp_ns(k, dt)
        for topic, msg in step_messages(spec, k):
            if k == 5 and topic == contract.MOTOR:
                yield topic, convert.motor_to_msg(t, math.nan, 1.0, 72.0)  # nonfinite
            if k == 7 and topic == contract.JOINT_STATES:
                yield topic, convert.joint_states_to_msg(t, ["gear"], [0.0], [1.0], [0.0])
            if k == 11 and topic == contract.COMMAND:
                yield topic, convert.command_to_msg(t + dt // 3, 0.1, 0.1, 0.0)  # off grid
            if k == 15 and topic == contract.BATTERY:
                yield topic, convert.battery_to_msg(t, 72.0, 1.0, 2.0)  # SOC 200 %: range
            if k == 13 and topic == contract.PLANT_STATE:
                yield topic, _big_endian(msg, topic)
                continue
            yield topic, msg
            if k == 9 and topic == contract.VEHICLE_SPEED:
                yield topic, msg  # duplicate


def run_monitor(run_dir, fast, spec):
    ctx = rclpy.Context()
    domain, lock = procs.hold_ros_domain()
    rclpy.init(context=ctx, domain_id=domain)
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    mon = EnergyMonitor(params=MonitorNodeParams(
        run_dir=str(run_dir), model="synthetic", publish_period_s=0.2, flush_period_s=0.2,
        fast_decode=fast), context=ctx)
    player = rclpy.create_node("player", context=ctx)
    pubs = {name: player.create_publisher(_msg_class(t), name, topic_qos(name))
            for name, t in bagio.recorded_topics() if name != contract.ENERGY_INDICES}
    ex.add_node(mon)
    ex.add_node(player)

    def wait(cond, what, timeout_s=300.0):
        t_end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > t_end:
                raise AssertionError(f"timeout waiting for {what}")
            ex.spin_once(timeout_sec=0.01)

    def received():
        return sum(mon.core.accepted.values()) + mon.core.counters()["rejected_total"]

    try:
        wait(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()), "matched")
        for topic, msg in messages(spec):
            want = received() + 1
            pubs[topic].publish(msg)  # bytes: published as serialized
            if topic == contract.PROFILE_END:
                wait(lambda: mon.core.end_k is not None, "reference/end")
            elif topic == contract.PLANT_START:
                continue  # latched; no count moves (sim: the origin is 0 already)
            else:
                wait(lambda: received() >= want or mon.done.done(), topic)
        wait(lambda: mon.done.done(), "monitor done")
        declined = None if mon.fast is None else dict(mon.fast.declined)
    finally:
        for n in (mon, player):
            n.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
        lock.close()
    rep = json.loads((run_dir / "report.json").read_text())
    rows = [(t, bytes(raw)) for t, _, _, raw in bagio.iter_messages(run_dir / "bag")
            if bagio.contract_name(t) in contract.TOPICS_BY_NAME
            and bagio.contract_name(t) != contract.ENERGY_INDICES]
    return rep, declined, rows


def test_fast_decode_gives_the_reference_report_and_bag(tmp_path):
    spec = SynthSpec(n_steps=40)
    (tmp_path / "fast").mkdir()
    (tmp_path / "ref").mkdir()
    fast = run_monitor(tmp_path / "fast", True, spec)
    ref = run_monitor(tmp_path / "ref", False, spec)
    assert ref[1] is None
    reps = [{k: v for k, v in r[0].items() if k != "wall_s"} for r in (fast, ref)]
    assert json.dumps(reps[0], sort_keys=True) == json.dumps(reps[1], sort_keys=True)
    rep = reps[0]
    assert rep["complete"] is True and rep["steps"] == spec.n_steps
    assert rep["missing_steps"] == 0
    assert rep["rejected"] == {
        contract.BATTERY: {"range": 1}, contract.COMMAND: {"off_grid": 1},
        contract.JOINT_STATES: {"unknown_joint": 1}, contract.MOTOR: {"nonfinite": 1},
        contract.VEHICLE_SPEED: {"duplicate": 1}}
    assert rep["messages"][contract.PLANT_STATE] == spec.n_steps  # the big-endian one too
    # declined: the big-endian message only (the bad values are rejected from the bytes,
    # the duplicate and the off-grid stamp by the core; reference/end is never offered)
    assert fast[1] == {contract.PLANT_STATE: 1}
    # ten loop topics a step, reference/end and plant/start once, five extra messages
    assert fast[2] == ref[2] and len(fast[2]) == spec.n_steps * 10 + 2 + 5
