"""The applied duty in the loop nodes (``kalman``, ``kalman_im``, ``lqi``, ``lqi_ff``): which
``plant/motor`` sample of which step each node uses, over DDS with recording stand-in cores.

* estimator (``kalman_im``), sim: step k waits for ``plant/joint_states`` *and*
  ``plant/motor`` of t_k (not for any command: it does not subscribe to it), then
  ``predict(V_m / (K_c V_b))`` (k > 0) and ``update((y_k, i_m,k))``; ``kalman`` the same
  with ``update(y_k)``;
* estimator, realtime: a sample waits for the motor sample of its stamp only until a later
  sample arrives; then the newest older motor sample stands in (counted);
* controller (``lqi_ff``), sim: answers step k only with state, reference and motor sample
  of t_k, with ``u_a`` NaN at k = 0 and ``V_m / (K_c V_b)`` of t_k after;
* controller, realtime: the same bounded wait as the estimator;
* the planner's subscriber counts and ``k_c`` for these kinds, and the parameters they
  require.

The end-to-end equality with the offline engine is ``tests/test_ros_monitor_cycle.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ibev_msgs_py import contract

DT_NS = 10_000_000
K_C = 2.0  # not 1, so that a missing K_c shows


def motor_msg(k, u_a, i_m_a, v_b_v=60.0):
    """The drive's sample of step k that applied duty ``u_a``: V_m = K_c V_b u_a."""
    from ibev_msgs_py import convert
    return convert.motor_to_msg(k * DT_NS, i_m_a, K_C * v_b_v * u_a, v_b_v)


class RecordingFilter:
    """Stand-in estimator core: records predict / update calls (``kalman_im``: it measures
    the motor current)."""

    applied_input = True
    measures_current = True

    def __init__(self, x0):
        self.x = np.zeros(1)
        self.calls = []

    def predict(self, u, dt_s):
        self.calls.append(("predict", u))

    def update(self, y):
        self.calls.append(("update", tuple(y) if self.measures_current else y))


class RecordingOutputFilter(RecordingFilter):
    """Stand-in of ``kalman``: predicts with the applied duty, updates on ``y`` alone."""

    measures_current = False


def estimator_rig(ros_nodes, spin_until, time_mode, kind="kalman_im"):
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    from ibev_estimator.node import EstimatorNode, EstimatorNodeParams
    from ibev_msgs_py import convert
    from ibev_msgs_py.ros import make_executor, publish_start, topic_qos

    ctx, made = ros_nodes
    cores = []
    core_class = RecordingFilter if kind == "kalman_im" else RecordingOutputFilter
    est = EstimatorNode(core_factory=lambda x0: cores.append(core_class(x0)) or cores[-1],
                        state_names=("v_mps",),
                        params=EstimatorNodeParams(linear_model_path="-", kind=kind,
                                                   k_c=K_C, time_mode=time_mode,
                                                   x0_source="zeros",
                                                   expected_subscribers=0), context=ctx)
    drv = rclpy.create_node("driver", context=ctx)
    made += [est, drv]
    pub_js = drv.create_publisher(JointState, contract.JOINT_STATES,
                                  topic_qos(contract.JOINT_STATES))
    pub_m = drv.create_publisher(Vector3Stamped, contract.MOTOR, topic_qos(contract.MOTOR))
    drv.start_pub = publish_start(drv, 0)  # realtime: step 0 at stamp 0 (the start protocol)
    ex = make_executor("single", context=ctx)
    ex.add_node(est)
    ex.add_node(drv)
    # no command publisher anywhere: the node must not wait for one
    spin_until(ex, lambda: pub_js.get_subscription_count() >= 1
               and pub_m.get_subscription_count() >= 1, "the estimator's samples")
    assert est.sub_cmd is None
    core = cores[0]

    def send_js(k, y):
        pub_js.publish(convert.joint_states_to_msg(k * DT_NS, ["motor"], [0.0], [y], [0.0]))
        spin_until(ex, lambda: est.inputs.newest(contract.JOINT_STATES) == k, f"sample {k}")

    def send_m(k, u_a, i_m):
        pub_m.publish(motor_msg(k, u_a, i_m))
        spin_until(ex, lambda: est.inputs.newest(contract.MOTOR) == k, f"motor sample {k}")

    return est, core, send_js, send_m, ex


@pytest.mark.ros
def test_sim_estimator_waits_for_the_motor_sample_of_its_step(ros_nodes, spin_until):
    est, core, send_js, send_m, ex = estimator_rig(ros_nodes, spin_until, "sim")
    send_js(0, 1.0)
    assert core.calls == [] and est.k_next == 0  # the motor sample of step 0 is missing
    send_m(0, 0.9, 11.0)  # step 0: update alone (no duty applied before it)
    assert core.calls == [("update", (1.0, 11.0))]
    send_m(1, 0.25, 12.0)  # motor first this time
    assert len(core.calls) == 1 and est.k_next == 1
    send_js(1, 2.0)
    assert core.calls[1:] == [("predict", pytest.approx(0.25, rel=1e-15)),
                              ("update", (2.0, 12.0))]
    assert est.inputs.rejected == {}
    ex.shutdown()


@pytest.mark.ros
def test_sim_paper_filter_predicts_with_the_applied_duty_and_updates_on_y(ros_nodes,
                                                                        spin_until):
    est, core, send_js, send_m, ex = estimator_rig(ros_nodes, spin_until, "sim", "kalman")
    send_js(0, 1.0)
    send_m(0, 0.9, 11.0)
    assert core.calls == [("update", 1.0)]
    send_m(1, 0.25, 12.0)
    send_js(1, 2.0)
    assert core.calls[1:] == [("predict", pytest.approx(0.25, rel=1e-15)), ("update", 2.0)]
    assert est.inputs.rejected == {}
    ex.shutdown()


@pytest.mark.ros
def test_realtime_estimator_bounded_wait_then_the_newest_older_motor_sample(ros_nodes,
                                                                            spin_until):
    est, core, send_js, send_m, ex = estimator_rig(ros_nodes, spin_until, "realtime")
    send_m(0, 0.1, 10.0)
    send_js(0, 1.0)
    assert core.calls == [("update", (1.0, 10.0))]  # the first: no prediction
    send_js(1, 2.0)
    assert len(core.calls) == 1  # waits for motor(1)
    send_m(1, 0.3, 13.0)
    assert core.calls[1:] == [("predict", pytest.approx(0.3, rel=1e-15)),
                              ("update", (2.0, 13.0))]
    send_js(2, 3.0)  # motor(2) never comes ...
    assert len(core.calls) == 3
    send_js(3, 4.0)  # ... a later sample ends the wait: motor(1) stands in for step 2
    assert core.calls[3:] == [("predict", pytest.approx(0.3, rel=1e-15)),
                              ("update", (3.0, 13.0))]
    send_m(3, 0.5, 15.0)
    assert core.calls[5:] == [("predict", pytest.approx(0.5, rel=1e-15)),
                              ("update", (4.0, 15.0))]
    assert est.stand_ins == 1
    assert est.input_summary()["stand_in"] == {contract.MOTOR: 1}
    ex.shutdown()


class RecordingLaw:
    """Stand-in lqi_ff core: records (x_hat, r, u_applied)."""

    tracks_applied_duty = True

    def __init__(self):
        self.calls = []

    def step(self, x_hat, r, u_applied):
        self.calls.append((float(x_hat[0]), r, u_applied))
        return 0.1


def controller_rig(ros_nodes, spin_until, time_mode):
    import rclpy
    from geometry_msgs.msg import TwistStamped, Vector3Stamped
    from sensor_msgs.msg import JointState

    from ibev_controller.node import ControllerNode, ControllerNodeParams
    from ibev_msgs_py import convert
    from ibev_msgs_py.ros import make_executor, publish_start, topic_qos

    ctx, made = ros_nodes
    law = RecordingLaw()
    ctl = ControllerNode(core=law, state_names=("v_mps",), speed_to_output=1.0,
                         params=ControllerNodeParams(linear_model_path="-", controller="lqi_ff",
                                                     i_max_a=700.0, k_c=K_C,
                                                     time_mode=time_mode,
                                                     state_timeout_s=0.0), context=ctx)
    drv = rclpy.create_node("driver", context=ctx)
    made += [ctl, drv]
    pub_ref = drv.create_publisher(TwistStamped, contract.SPEED_REFERENCE,
                                   topic_qos(contract.SPEED_REFERENCE))
    pub_state = drv.create_publisher(JointState, contract.ESTIMATE, topic_qos(contract.ESTIMATE))
    pub_m = drv.create_publisher(Vector3Stamped, contract.MOTOR, topic_qos(contract.MOTOR))
    cmds = []
    drv.create_subscription(Vector3Stamped, contract.COMMAND,
                            lambda m: cmds.append(convert.stamp_of(m)),
                            topic_qos(contract.COMMAND))
    drv.start_pub = publish_start(drv, 0)  # realtime: step 0 at stamp 0 (the start protocol)
    ex = make_executor("single", context=ctx)
    ex.add_node(ctl)
    ex.add_node(drv)
    spin_until(ex, lambda: ctl.armed, "the controller armed")

    def send(kind, k, *vals):
        if kind == "state":
            pub_state.publish(convert.labelled_to_msg(k * DT_NS, ["v_mps"], np.array([vals[0]])))
            topic = contract.ESTIMATE
        elif kind == "ref":
            pub_ref.publish(convert.speed_to_msg(k * DT_NS, vals[0]))
            topic = contract.SPEED_REFERENCE
        else:
            pub_m.publish(motor_msg(k, *vals))
            topic = contract.MOTOR
        spin_until(ex, lambda: ctl.inputs.newest(topic) == k, f"{kind} {k}")

    def step(kind, k, *vals):
        send(kind, k, *vals)
        spin_until(ex, lambda: len(cmds) == len(law.calls), "the commands sent")

    return ctl, law, step, ex


@pytest.mark.ros
def test_sim_controller_answers_with_the_applied_duty_of_its_step(ros_nodes, spin_until):
    ctl, law, step, ex = controller_rig(ros_nodes, spin_until, "sim")
    step("state", 0, 1.0)
    step("ref", 0, 5.0)
    assert law.calls == []  # waits for plant/motor of step 0, though it does not use it
    step("motor", 0, 0.9, 100.0)
    assert len(law.calls) == 1 and law.calls[0][:2] == (1.0, 5.0)
    assert math.isnan(law.calls[0][2])  # k = 0: no command before it
    step("motor", 1, 0.35, 100.0)
    step("state", 1, 2.0)
    assert len(law.calls) == 1
    step("ref", 1, 6.0)
    assert law.calls[1] == (2.0, 6.0, pytest.approx(0.35, rel=1e-15))
    assert ctl.inputs.rejected == {}
    ex.shutdown()


@pytest.mark.ros
def test_realtime_controller_bounded_wait_for_the_motor_sample(ros_nodes, spin_until):
    ctl, law, step, ex = controller_rig(ros_nodes, spin_until, "realtime")
    step("motor", 0, 0.9, 100.0)
    step("state", 0, 1.0)
    step("ref", 0, 5.0)
    assert len(law.calls) == 1 and math.isnan(law.calls[0][2])
    step("motor", 1, 0.2, 100.0)
    step("state", 1, 2.0)
    step("ref", 1, 6.0)
    assert law.calls[1] == (2.0, 6.0, pytest.approx(0.2, rel=1e-15))
    step("state", 2, 3.0)
    step("ref", 2, 7.0)
    assert len(law.calls) == 2  # waits for motor(2)
    step("state", 3, 4.0)  # a later input ends the wait: motor(1) stands in
    assert law.calls[2] == (3.0, 7.0, pytest.approx(0.2, rel=1e-15))
    step("motor", 3, 0.6, 100.0)
    step("ref", 3, 8.0)
    assert law.calls[3] == (4.0, 8.0, pytest.approx(0.6, rel=1e-15))
    assert ctl.stand_ins == 1 and ctl.input_summary()["stand_in"] == {contract.MOTOR: 1}
    ex.shutdown()


@pytest.mark.ros
def test_realtime_references_ahead_of_their_step_do_not_end_the_wait(ros_nodes, spin_until):
    """The realtime profile publishes each reference a step ahead: a reference of a later
    stamp is no sign that a later step has begun, so the step still waits for its own
    motor sample (a state or motor sample of a later stamp would end it)."""
    ctl, law, step, ex = controller_rig(ros_nodes, spin_until, "realtime")
    step("motor", 0, 0.9, 100.0)
    step("state", 0, 1.0)
    step("ref", 0, 5.0)
    step("ref", 1, 6.0)
    step("ref", 2, 7.0)  # two steps ahead
    step("state", 1, 2.0)
    assert len(law.calls) == 1  # waits for motor(1), no stand-in
    step("motor", 1, 0.2, 100.0)
    assert law.calls[1] == (2.0, 6.0, pytest.approx(0.2, rel=1e-15))
    assert ctl.stand_ins == 0
    ex.shutdown()


# ------------------------------------------------------------------ planner and parameters
@pytest.fixture
def linear_model(imk1_linear_model):
    return imk1_linear_model


@pytest.mark.parametrize("estimator, controller, motor, command, est_kc, ctl_kc", [
    ("luenberger5", "pi", 1, 3, False, False),    # the monitor reads plant/motor
    ("kalman", "pi", 2, 2, True, False),          # + estimator; it leaves the command
    ("luenberger5", "lqi", 2, 3, False, True),    # + controller
    ("kalman", "lqi", 3, 2, True, True),          # the paper's pair
    ("kalman_im", "lqi", 3, 2, True, True),
    ("kalman", "lqi_ff", 3, 2, True, True),
    ("kalman_im", "lqi_ff", 3, 2, True, True),
    ("none", "lqi_ff", 2, 2, False, True),
])
def test_plan_counts_the_motor_subscribers_and_sets_k_c(tmp_path, linear_model, estimator,
                                                        controller, motor, command, est_kc,
                                                        ctl_kc):
    from ibev_energy.monitor import composed
    from ibev_plant.node import parse_expect
    from ibev_plant.params import default_params
    blocks = composed.plan("IMK-1", "flat", estimator, 100.0, False, 0, linear_model,
                           tmp_path / "run", controller=controller).params
    expect = parse_expect(blocks["plant"]["expect"])
    assert expect[contract.MOTOR] == motor
    assert blocks["controller"]["expected_subscribers"] == command
    assert blocks["controller"]["controller"] == controller
    assert blocks["energy_monitor"]["controller"] == controller
    k_c = default_params("liion").motor.k_c
    assert ("k_c" in blocks.get("estimator", {})) == est_kc
    assert ("k_c" in blocks["controller"]) == ctl_kc
    if est_kc:
        assert blocks["estimator"]["k_c"] == k_c
    if ctl_kc:
        assert blocks["controller"]["k_c"] == k_c


def test_applied_input_kinds_refuse_a_missing_k_c_or_current_limit():
    from ibev_controller.node import ControllerNodeParams
    from ibev_estimator.node import EstimatorNodeParams
    with pytest.raises(ValueError, match="k_c: nan is not accepted with kind 'kalman_im'"):
        EstimatorNodeParams(linear_model_path="x.json", kind="kalman_im")
    with pytest.raises(ValueError, match="k_c: -1.0 is not accepted with kind 'kalman'"):
        EstimatorNodeParams(linear_model_path="x.json", kind="kalman", k_c=-1.0)
    assert EstimatorNodeParams(linear_model_path="x.json", kind="kalman", k_c=1.0).applied_input
    # kalman without k_c: a drive that reports no applied duty; it predicts with the command
    assert not EstimatorNodeParams(linear_model_path="x.json", kind="kalman").applied_input
    assert not EstimatorNodeParams(linear_model_path="x.json", kind="luenberger5").applied_input
    with pytest.raises(ValueError, match="i_max_a: nan is not accepted with controller "
                                         "'lqi_ff'"):
        ControllerNodeParams(linear_model_path="x.json", controller="lqi_ff", k_c=1.0)
    with pytest.raises(ValueError, match="k_c: nan is not accepted"):
        ControllerNodeParams(linear_model_path="x.json", controller="lqi_ff", i_max_a=700.0)
    with pytest.raises(ValueError, match="k_c: -1.0 is not accepted with controller 'lqi'"):
        ControllerNodeParams(linear_model_path="x.json", controller="lqi", k_c=-1.0)
    assert ControllerNodeParams(linear_model_path="x.json", controller="lqi",
                                k_c=1.0).applied_input  # no i_max_a needed
    # lqi without k_c: a drive that reports no applied duty
    assert not ControllerNodeParams(linear_model_path="x.json", controller="lqi").applied_input
    assert not ControllerNodeParams(linear_model_path="x.json", controller="pi").applied_input


def test_the_catalogue_names_the_cores_that_take_the_applied_duty():
    """``APPLIED_INPUT_*`` (what the planner and the nodes subscribe by) agree with the
    cores' own flags (what the offline engines switch on)."""
    from ibev_energy.offline.scenario import make_controller
    from ibev_estimator import make_estimator
    from ibev_msgs_py import catalogue
    from ibev_plant.linearize import linearize
    from ibev_plant.params import default_params
    lin = linearize("IMK-1")
    for kind in catalogue.NODE_ESTIMATORS:
        est = make_estimator(kind, lin, 0.01)
        assert bool(getattr(est, "applied_input", False)) == (
            kind in catalogue.APPLIED_INPUT_ESTIMATORS), kind
    for kind in catalogue.CONTROLLERS:
        _, ctl = make_controller(kind, lin, default_params("liion"), 0.01, "IMK-1")
        assert bool(getattr(ctl, "tracks_applied_duty", False)) == (
            kind in catalogue.APPLIED_INPUT_CONTROLLERS), kind
