"""Per-stamp buffers of the loop nodes stay bounded when one input stops (realtime).

* ``InputGuard.bound`` (pure): keeps the steps within ``keep_steps`` of the newest, counts
  what it drops per topic, logs once per burst, and the node's input-counter record carries
  ``dropped``;
* a realtime controller fed references only (its estimator stopped) for many steps keeps at
  most ``max_pending_steps + 1`` of them, counts the rest, and still answers the newest
  reference once a state comes; the same for states without references;
* a realtime estimator without its x0 (``plant/state`` never comes) buffers at most
  ``max_pending_steps + 1`` samples.
"""

from __future__ import annotations


import numpy as np
import pytest

from ibev_msgs_py import contract
from ibev_msgs_py.validate import InputGuard

DT_NS = 10_000_000


def test_bound_keeps_the_newest_steps_and_counts_the_rest():
    logged = []
    clock = [0.0]
    g = InputGuard(DT_NS, 0, log=logged.append, now_s=lambda: clock[0])
    buf = {}
    for k in range(1000):
        buf[k * DT_NS] = float(k)
        g.bound("reference/speed", buf, k * DT_NS, keep_steps=20)
        assert len(buf) <= 21
    assert sorted(buf) == [k * DT_NS for k in range(979, 1000)]
    assert g.dropped == {"reference/speed": 979}
    assert len(logged) == 1 and "dropped 1 buffered reference/speed message(s)" in logged[0]
    clock[0] = 10.0  # a new burst after a quiet spell: logged again
    buf[2000 * DT_NS] = 0.0
    assert g.bound("reference/speed", buf, 2000 * DT_NS, keep_steps=20) == 21
    assert buf == {2000 * DT_NS: 0.0} and len(logged) == 2
    assert g.summary("/controller") == {"node": "/controller", "rejected": {},
                                        "rejected_total": 0,
                                        "dropped": {"reference/speed": 1000}}
    assert "dropped" not in InputGuard(DT_NS).summary("/x")  # unchanged record without drops
    with pytest.raises(ValueError, match="keep_steps must be >= 0, got -1"):
        g.bound("reference/speed", buf, 0, keep_steps=-1)


# --------------------------------------------------------------------- nodes, over DDS
@pytest.mark.ros
def test_realtime_controller_fed_references_only_stays_bounded(ros_nodes, spin_until):
    import rclpy
    from geometry_msgs.msg import TwistStamped, Vector3Stamped
    from sensor_msgs.msg import JointState

    from ibev_controller.node import ControllerNode, ControllerNodeParams
    from ibev_msgs_py import convert
    from ibev_msgs_py.ros import make_executor, publish_start, topic_qos

    class Law:
        def step(self, x_hat, r):
            return 0.25

    ctx, made = ros_nodes
    keep = 40
    ctl = ControllerNode(core=Law(), state_names=("v_mps",), speed_to_output=8.0,
                         params=ControllerNodeParams(linear_model_path="-", time_mode="realtime",
                                                     state_timeout_s=0.0,
                                                     max_pending_steps=keep), context=ctx)
    drv = rclpy.create_node("driver", context=ctx)
    made += [ctl, drv]
    drv.start_pub = publish_start(drv, 0)  # the start protocol: step 0 at stamp 0
    pub_ref = drv.create_publisher(TwistStamped, contract.SPEED_REFERENCE,
                                   topic_qos(contract.SPEED_REFERENCE))
    pub_state = drv.create_publisher(JointState, contract.ESTIMATE, topic_qos(contract.ESTIMATE))
    cmds = []
    drv.create_subscription(Vector3Stamped, contract.COMMAND,
                            lambda m: cmds.append(convert.stamp_of(m)),
                            topic_qos(contract.COMMAND))
    ex = make_executor("single", context=ctx)
    ex.add_node(ctl)
    ex.add_node(drv)
    spin_until(ex, lambda: ctl.armed, "the controller armed")
    n_refs = 600
    sizes = []
    for k in range(n_refs):  # lock-step: each reference taken before the next is sent
        pub_ref.publish(convert.speed_to_msg(k * DT_NS, 5.0))
        spin_until(ex, lambda: ctl.inputs.newest(contract.SPEED_REFERENCE) == k, f"ref {k}")
        sizes.append(len(ctl.refs))
    assert max(sizes) == keep + 1 and len(ctl.refs) == keep + 1
    assert sorted(ctl.refs) == [k * DT_NS for k in range(n_refs - keep - 1, n_refs)]
    assert ctl.inputs.dropped == {contract.SPEED_REFERENCE: n_refs - keep - 1}
    assert cmds == [] and ctl.steps == 0  # no state, no command
    newest = (n_refs - 1) * DT_NS
    pub_state.publish(convert.labelled_to_msg(newest, ["v_mps"], np.array([1.0])))
    spin_until(ex, lambda: cmds, "the command of the newest reference")
    assert cmds == [newest] and ctl.refs == {} and ctl.states == {}
    # states without references (the profile stopped): bounded the same way
    for j in range(1, 200):
        stamp = newest + j * DT_NS
        pub_state.publish(convert.labelled_to_msg(stamp, ["v_mps"], np.array([1.0])))
        spin_until(ex, lambda: ctl.inputs.newest(contract.ESTIMATE) == n_refs - 1 + j,
                    f"state {j}")
    assert len(ctl.states) == keep + 1
    assert ctl.inputs.dropped[contract.ESTIMATE] == 199 - keep - 1
    summary = ctl.input_summary()
    assert summary["dropped"] == {contract.ESTIMATE: 199 - keep - 1,
                                  contract.SPEED_REFERENCE: n_refs - keep - 1}
    ex.shutdown()


@pytest.mark.ros
def test_realtime_estimator_without_x0_buffers_a_bounded_number_of_samples(ros_nodes,
                                                                          spin_until):
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    from ibev_estimator.node import EstimatorNode, EstimatorNodeParams
    from ibev_msgs_py import convert
    from ibev_msgs_py.ros import make_executor, publish_start, topic_qos

    ctx, made = ros_nodes
    keep = 30
    est = EstimatorNode(core_factory=lambda x0: None, state_names=("v_mps",),
                        params=EstimatorNodeParams(linear_model_path="-", time_mode="realtime",
                                                   x0_source="plant_state",
                                                   expected_subscribers=0,
                                                   max_pending_steps=keep), context=ctx)
    drv = rclpy.create_node("driver", context=ctx)
    made += [est, drv]
    drv.start_pub = publish_start(drv, 0)  # the start protocol: step 0 at stamp 0
    drv.create_publisher(Vector3Stamped, contract.COMMAND, topic_qos(contract.COMMAND))
    pub_js = drv.create_publisher(JointState, contract.JOINT_STATES,
                                  topic_qos(contract.JOINT_STATES))
    ex = make_executor("single", context=ctx)
    ex.add_node(est)
    ex.add_node(drv)
    spin_until(ex, lambda: pub_js.get_subscription_count() >= 1, "the estimator's samples")
    n = 300
    for k in range(n):
        pub_js.publish(convert.joint_states_to_msg(k * DT_NS, ["motor"], [0.0], [1.0], [0.0]))
        spin_until(ex, lambda: est.inputs.newest(contract.JOINT_STATES) == k, f"sample {k}")
    assert est.core is None and len(est.meas) == keep + 1
    assert est.inputs.dropped == {contract.JOINT_STATES: n - keep - 1}
    ex.shutdown()

