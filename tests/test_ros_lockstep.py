"""Lock-step protocol on stand-in cores: the ROS loop does exactly the offline arithmetic.

Profile, plant, estimator and controller nodes run in one process with cores written here
(a first-order vehicle, a scalar observer, a PI law): the commands and the energy that
cross the topics must equal a plain Python loop over the same cores bit for bit, and
every step must be answered exactly once.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import TwistStamped, Vector3Stamped  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from ibev_msgs_py import contract, convert  # noqa: E402
from ibev_msgs_py.ros import IbevNode, make_executor, spin_nodes  # noqa: E402

pytestmark = pytest.mark.ros

N_RATIO = 8.0  # omega_m per m/s (stand-in final drive / wheel radius)


class FirstOrderVehicle:
    """v' = (b u - v) / tau, exact zero-order-hold step; energy = integral of b u v."""

    state_names = ("v_mps",)
    output_kind = "speed"

    def __init__(self, dt_s, tau_s=2.0, b_mps=30.0, noise_std=0.0, seed=0):
        self.dt_s, self.tau_s, self.b = dt_s, tau_s, b_mps
        self.a = math.exp(-dt_s / tau_s)
        self.v = 0.0
        self.rng = np.random.default_rng(seed)
        self.noise_std = noise_std
        self.energy = {"E4_J": 0.0, "E1_V2s": 0.0}

    def measure(self):
        y = N_RATIO * self.v
        if self.noise_std:
            y += self.noise_std * self.rng.standard_normal()
        return SimpleNamespace(y=y, omega_m_radps=N_RATIO * self.v, omega_w_radps=self.v,
                               torque_m_nm=0.0, i_m_a=10.0 * self.v, v_m_v=1.0, v_b_v=72.0,
                               i_b_a=1.0, soc_frac=0.9, temp_c=math.nan, speed_mps=self.v)

    def step(self, u, grade_frac=0.0):
        v_end = self.b * u + (self.v - self.b * u) * self.a
        self.energy["E4_J"] += self.b * u * 0.5 * (self.v + v_end) * self.dt_s
        self.energy["E1_V2s"] += u * u * self.dt_s
        self.v = v_end

    def state_as(self, names):
        return [self.v for _ in names]


class Observer:
    """Scalar observer on the output speed (predict with the model, correct with gain)."""

    def __init__(self, dt_s, x0):
        self.a = math.exp(-dt_s / 2.0)
        self.x = np.array(x0, dtype=float)
        self.variances = np.zeros(1)

    def predict(self, u, dt_s):
        self.x = np.array([30.0 * u + (self.x[0] - 30.0 * u) * self.a])

    def update(self, y):
        self.x = self.x + 0.3 * (y / N_RATIO - self.x)


class PiLaw:
    def __init__(self, dt_s):
        self.dt_s, self.integrator, self.u_unsat = dt_s, 0.0, 0.0

    def step(self, x_hat, r):
        e = r / N_RATIO - float(x_hat[0])
        v = 0.08 * e + 0.05 * self.integrator
        u = min(max(v, -1.0), 1.0)
        self.integrator += self.dt_s * e
        self.u_unsat = v
        return u


class FaultyLaw(PiLaw):
    """The PI law, but NaN, inf or an out-of-range duty on some steps (a broken controller)."""

    BAD = {10: math.nan, 20: math.inf, 30: 3.0, 35: -math.inf}

    def __init__(self, dt_s):
        super().__init__(dt_s)
        self.k = 0

    def step(self, x_hat, r):
        u = super().step(x_hat, r)
        bad = self.BAD.get(self.k % 40)
        self.k += 1
        return u if bad is None else bad


class Ramp:
    """Reference: ramp to 10 m/s then hold."""

    def __init__(self, n_steps):
        self.n_steps = n_steps

    def speed_mps(self, k):
        return min(10.0, 0.05 * k)

    def grade_frac(self, k):
        return 0.0


def offline(n_steps, dt_s, noise_std=0.0, seed=0, law=PiLaw):
    plant = FirstOrderVehicle(dt_s, noise_std=noise_std, seed=seed)
    est, ctl, ref = Observer(dt_s, [0.0]), law(dt_s), Ramp(n_steps)
    cmds = []
    u_valid = 0.0
    for k in range(n_steps):
        m = plant.measure()
        est.update(m.y)
        u = ctl.step(est.x, N_RATIO * ref.speed_mps(k))
        if math.isfinite(u) and -1.0 <= u <= 1.0:
            u_valid = u  # the plant (and the estimator) hold the last valid command
        est.predict(u_valid, dt_s)
        plant.step(u_valid)
        cmds.append(u)
    return cmds, dict(plant.energy)


class Recorder(IbevNode):
    """Counts the stamps of every loop topic; finishes on the final energy."""

    def __init__(self, n_steps, **kw):
        super().__init__("recorder", **kw)
        self.n_steps = n_steps
        self.stamps = {}
        self.cmds = {}
        self.energy = None
        for name, typ in ((contract.CLOCK, Clock), (contract.JOINT_STATES, JointState),
                          (contract.SPEED_REFERENCE, TwistStamped),
                          (contract.ESTIMATE, JointState), (contract.COMMAND, Vector3Stamped),
                          (contract.PLANT_ENERGY, JointState)):
            self.sub(typ, name, lambda msg, name=name: self._on(name, msg))

    def _on(self, name, msg):
        stamp = (convert.clock_from_msg(msg) if name == contract.CLOCK
                 else convert.stamp_of(msg))
        self.stamps.setdefault(name, []).append(stamp)
        if name == contract.COMMAND:
            self.cmds[stamp] = convert.command_from_msg(msg).u_c
        if name == contract.PLANT_ENERGY:
            self.energy = convert.energy_from_msg(msg)
            if len(self.stamps[name]) == self.n_steps:
                self.finish()


def run_loop(domain_id, n_steps, rate_hz=100.0, noise_std=0.0, seed=0, law=PiLaw):
    from ibev_controller.node import ControllerNode, ControllerNodeParams
    from ibev_estimator.node import EstimatorNode, EstimatorNodeParams
    from ibev_plant.node import PlantNode, PlantNodeParams
    from ibev_profiles.node import ProfileNode, ProfileParams

    dt_ns = contract.dt_ns_from_rate(rate_hz)
    dt_s = dt_ns * 1e-9
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    kw = {"context": ctx}
    try:
        rec = Recorder(n_steps, **kw)
        nodes = [
            rec,
            ProfileNode(reference=Ramp(n_steps), cycle_name="ramp",
                        params=ProfileParams(rate_hz=rate_hz, expected_subscribers=2,
                                             expected_end_subscribers=3), **kw),
            ControllerNode(core=law(dt_s), state_names=("v_mps",), speed_to_output=N_RATIO,
                           params=ControllerNodeParams(linear_model_path="-", rate_hz=rate_hz,
                                                       expected_subscribers=3), **kw),
            EstimatorNode(core_factory=lambda x0: Observer(dt_s, x0), state_names=("v_mps",),
                          params=EstimatorNodeParams(linear_model_path="-", rate_hz=rate_hz,
                                                     expected_subscribers=2), **kw),
            PlantNode(core=FirstOrderVehicle(dt_s, noise_std=noise_std, seed=seed),
                      params=PlantNodeParams(rate_hz=rate_hz, expect=(
                          "clock=2,plant/joint_states=2,plant/state=1,plant/energy=1")), **kw),
        ]
        ex = make_executor("events", context=ctx)
        for n in nodes:
            ex.add_node(n)
        finished = spin_nodes(nodes, ex, timeout_s=600.0)
        failures = [n.failure for n in nodes if n.failure]
        ex.shutdown()
        for n in nodes:
            n.destroy_node()
        rec.plant = nodes[-1]
        return finished, failures, rec
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.parametrize("noise_std", [0.0, 0.5])
def test_lockstep_matches_offline_bit_for_bit(noise_std, ros_domain):
    n = 300
    finished, failures, rec = run_loop(ros_domain, n, noise_std=noise_std, seed=7)
    assert failures == []
    assert finished
    dt_ns = contract.dt_ns_from_rate(100.0)
    expected = [k * dt_ns for k in range(n)]
    # every loop topic: each step exactly once, in order
    for name in (contract.CLOCK, contract.JOINT_STATES, contract.SPEED_REFERENCE,
                 contract.ESTIMATE, contract.COMMAND):
        assert sorted(rec.stamps[name]) == expected, name
    assert sorted(rec.stamps[contract.PLANT_ENERGY]) == [s + dt_ns for s in expected]
    cmds, energy = offline(n, dt_ns * 1e-9, noise_std=noise_std, seed=7)
    assert [rec.cmds[s] for s in expected] == cmds  # exact float64 equality
    stamp, e = rec.energy
    assert stamp == n * dt_ns
    assert e == energy
    assert e["E4_J"] > 0.0


def test_invalid_commands_are_rejected_counted_and_the_last_valid_one_held(ros_domain):
    n = 200
    finished, failures, rec = run_loop(ros_domain, n, law=FaultyLaw)
    assert finished and failures == []
    assert rec.plant.rejected == 4 * (n // 40)  # NaN, inf, 3.0, -inf in every 40 steps
    dt_ns = contract.dt_ns_from_rate(100.0)
    cmds, energy = offline(n, dt_ns * 1e-9, law=FaultyLaw)
    sent = [rec.cmds[k * dt_ns] for k in range(n)]
    assert [str(u) for u in sent] == [str(u) for u in cmds]  # NaN-safe comparison
    assert rec.energy[1] == energy
