"""Contract floor: the topic contract's lock-step traffic with no computation behind it.

Five bare nodes stand in for profile, plant, estimator, controller and energy monitor. They
publish and subscribe exactly what the sim-mode lock-step of the contract needs per step
(docs/ros_runtime.md): the plant sends ``clock`` and the five sample topics, the profile
answers ``clock`` with ``reference/speed``, the estimator answers ``plant/joint_states``
with ``estimator/state``, the controller answers the pair (state, reference) of one stamp
with ``control/command``, the plant answers the command with ``plant/energy`` and the next
step; the monitor takes every loop topic raw (no decoding, no bag) and publishes
``energy/ack`` every 10 steps, and the plant holds a step more than 50 steps ahead of
the last ack (the flow control of ``run_cycle.sh``). Messages have the real types, QoS and sizes (pre-built, only
the stamp changes). So the time per step is what the contract's 10 publications and 16
deliveries per step cost on rclpy + Fast DDS here, without any model, filter, validation or
recording: a lower bound for any implementation of the contract in Python.

Used by ``benchmarks/ros_loop.py``; alone::

    .venv/bin/python benchmarks/ros_floor.py [--steps 3000] [--mode composed|processes]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

PY = sys.executable
ROLES = ("monitor", "profile", "estimator", "controller", "plant")  # plant last: it starts
ACK_WINDOW_STEPS = 50  # as composed plan sets the plant's ack_window_steps
WARMUP_STEPS = 200  # steps before timing starts (discovery, first-message allocations)


def _labelled(names, with_velocity=False):
    from sensor_msgs.msg import JointState
    m = JointState(name=list(names))
    m.position = [0.1 * (i + 1) for i in range(len(names))]
    if with_velocity:
        m.velocity = [0.01] * len(names)
    return m


def _stamp(msg, t_ns):
    h = msg.header
    h.stamp.sec, h.stamp.nanosec = divmod(int(t_ns), 1_000_000_000)
    return msg


def make_node(role: str, steps: int):
    """A bare contract node of ``role`` (one of ROLES) for ``steps`` timed steps."""
    from geometry_msgs.msg import TwistStamped, Vector3Stamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import BatteryState, JointState
    from std_msgs.msg import Header

    from ibev_msgs_py import contract as c
    from ibev_msgs_py.ros import IbevNode, matched_subs

    dt_ns = c.dt_ns_from_rate(100.0)
    total = WARMUP_STEPS + steps

    class Floor(IbevNode):
        def __init__(self, **kw):
            super().__init__(f"floor_{role}", **kw)
            self.t_start = self.t_end = None
            checks = []
            if role == "plant":
                self.clock = self.pub(Clock, c.CLOCK)
                js = JointState(name=["motor", "wheel"], position=[1.0, 2.0],
                                velocity=[3.0, 4.0], effort=[5.0, 6.0])
                bat = BatteryState(voltage=300.0, current=-20.0, charge=50.0, capacity=60.0,
                                   percentage=0.9, temperature=float("nan"))
                self.samples = [
                    (self.pub(JointState, c.JOINT_STATES), js),
                    (self.pub(BatteryState, c.BATTERY), bat),
                    (self.pub(Vector3Stamped, c.MOTOR), Vector3Stamped()),
                    (self.pub(TwistStamped, c.VEHICLE_SPEED), TwistStamped()),
                    (self.pub(JointState, c.PLANT_STATE),
                     _labelled([f"x{i}_unit" for i in range(5)])),
                ]
                self.energy = (self.pub(JointState, c.PLANT_ENERGY),
                               _labelled([f"E{i}_J" for i in range(12)]))
                self.sub(Vector3Stamped, c.COMMAND, self._on_command)
                self.sub(Header, c.ENERGY_ACK, self._on_ack)
                self.k = -1
                self.acked = 0  # energies the monitor has taken
                self.held = None  # step held back by the ack window
                # every subscriber of the step's topics is there (estimator, profile, monitor)
                checks = [("clock", matched_subs(self.clock, 2)),
                          ("joint_states", matched_subs(self.samples[0][0], 2)),
                          ("energy", matched_subs(self.energy[0], 1))]
                self.when_ready(checks, self._begin, 60.0)
            elif role == "profile":
                self.out = self.pub(TwistStamped, c.SPEED_REFERENCE)
                self.ref = TwistStamped()
                self.sub(Clock, c.CLOCK, self._on_clock)
            elif role == "estimator":
                self.out = self.pub(JointState, c.ESTIMATE)
                self.est = _labelled([f"x{i}_unit" for i in range(5)], with_velocity=True)
                self.sub(JointState, c.JOINT_STATES, self._on_sample)
                self.sub(Vector3Stamped, c.COMMAND, lambda m: None)
            elif role == "controller":
                self.out = self.pub(Vector3Stamped, c.COMMAND)
                self.cmd = Vector3Stamped()
                self.state_ns = self.ref_ns = self.done_ns = -1
                self.sub(JointState, c.ESTIMATE, self._on_state)
                self.sub(TwistStamped, c.SPEED_REFERENCE, self._on_ref)
            elif role == "monitor":
                self.ack = self.pub(Header, c.ENERGY_ACK)
                self.n_energy = 0
                for t in c.loop_topics():
                    if t.name == c.GRADE_REFERENCE:
                        continue  # the timed cycle has no grade
                    cb = self._on_energy if t.name == c.PLANT_ENERGY else (lambda raw: None)
                    self.sub(_msg_class(t.msg_type), t.name, cb, raw=True)

        # plant ---------------------------------------------------------------------
        def _begin(self):
            self._publish_step(0)
            self._retry = self.create_timer(0.5, self._resend)

        def _resend(self):
            if self.k == 0:  # a first step lost while the others were still matching
                self._publish_step(0)

        def _publish_step(self, k):
            self.k = k
            t_ns = k * dt_ns
            clk = Clock()
            clk.clock.sec, clk.clock.nanosec = divmod(t_ns, 1_000_000_000)
            self.clock.publish(clk)
            for pub, msg in self.samples:
                pub.publish(_stamp(msg, t_ns))

        def _on_command(self, msg):
            t_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if t_ns != self.k * dt_ns:
                return
            if self.k == 0:
                self.destroy_timer(self._retry)
            pub, msg_e = self.energy
            pub.publish(_stamp(msg_e, t_ns + dt_ns))
            if self.k + 1 == WARMUP_STEPS:
                self.t_start = time.perf_counter()
            if self.k + 1 >= total:
                self.t_end = time.perf_counter()
                self.finish()
                return
            if self.k + 1 - self.acked > ACK_WINDOW_STEPS:
                self.held = self.k + 1
                return
            self._publish_step(self.k + 1)

        def _on_ack(self, msg):
            self.acked = max(self.acked, msg.stamp.sec * 1_000_000_000 + msg.stamp.nanosec)
            if self.held is not None and self.held - self.acked <= ACK_WINDOW_STEPS:
                k, self.held = self.held, None
                self._publish_step(k)

        # profile / estimator / controller ---------------------------------------------
        def _on_clock(self, msg):
            self.ref.header.stamp = msg.clock
            self.out.publish(self.ref)
            if msg.clock.sec * 1_000_000_000 + msg.clock.nanosec >= (total - 1) * dt_ns:
                self.finish()

        def _on_sample(self, msg):
            self.est.header.stamp = msg.header.stamp
            self.out.publish(self.est)
            if msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec \
                    >= (total - 1) * dt_ns:
                self.finish()

        def _on_state(self, msg):
            self.state_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            self._try(msg.header.stamp)

        def _on_ref(self, msg):
            self.ref_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            self._try(msg.header.stamp)

        def _try(self, stamp):
            if self.state_ns == self.ref_ns and self.state_ns >= self.done_ns:  # >=: resends
                self.done_ns = self.state_ns
                self.cmd.header.stamp = stamp
                self.out.publish(self.cmd)
                if self.done_ns >= (total - 1) * dt_ns:
                    self.finish()

        # monitor --------------------------------------------------------------------
        def _on_energy(self, raw):
            self.n_energy += 1
            if self.n_energy % 10 == 0:  # the stamp carries the count (ns field)
                ack = Header()
                ack.stamp.sec, ack.stamp.nanosec = divmod(self.n_energy, 1_000_000_000)
                self.ack.publish(ack)
            if self.n_energy >= total:
                self.finish()

    return Floor


def _msg_class(msgtype: str):
    import importlib
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def floor_composed(steps: int, domain_id: int, timeout_s: float = 900.0) -> float:
    """Seconds per step of the contract floor with the five nodes on one EventsExecutor."""
    import rclpy
    from ibev_msgs_py.ros import make_executor, spin_nodes
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    try:
        nodes = [make_node(r, steps)(context=ctx) for r in ROLES]
        ex = make_executor("events", context=ctx)
        for n in nodes:
            ex.add_node(n)
        if not spin_nodes(nodes[-1:], ex, timeout_s=timeout_s):
            raise RuntimeError(f"contract floor (composed) did not finish in {timeout_s:g} s")
        plant = nodes[-1]
        per_step = (plant.t_end - plant.t_start) / steps
        ex.shutdown()
        for n in nodes:
            n.destroy_node()
        return per_step
    finally:
        rclpy.try_shutdown(context=ctx)


def floor_processes(steps: int, domain_id: int, timeout_s: float = 900.0) -> float:
    """Seconds per step of the contract floor with one process per node."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "floor.json"
        run_children([[PY, __file__, "--child", r, "--steps", str(steps), "--out", str(out)]
                      for r in ROLES], env, timeout_s, result=out)
        return json.loads(out.read_text())["per_step_s"]


def run_children(cmds, env, timeout_s: float = 900.0, result=None) -> int:
    """Start ``cmds`` in order, wait for the last (the one that times), then give the others
    60 s to finish; whatever still runs is terminated (killed after 10 s), with a warning:
    the timing is complete by then. The last one's exit code.

    ``result``: the file the timed child writes; one missing after a clean exit is an error
    that shows every child's exit status and log tail (before their logs go).

    The children stay in this process's group (a ``killpg`` of the benchmark reaches them)
    and get SIGTERM if this process dies. If the timed child does not end within
    ``timeout_s``, or ends with a failure, every child is stopped and RuntimeError gives
    each one's exit status and log tail.
    """
    from ibev_msgs_py import procs
    with tempfile.TemporaryDirectory(prefix="ibev-bench-children-") as logs:
        children = [procs.Child(cmd, env=env, log_dir=logs, name=f"child{i}-{cmd[3]}",
                                own_group=False, merge_stderr=True)
                    for i, cmd in enumerate(cmds)]
        try:
            try:
                rc = children[-1].wait(timeout_s)
            except procs.ChildTimeout:
                raise RuntimeError(f"the timed child did not end within {timeout_s:g} s; "
                                   "all stopped:\n" + _describe(children)) from None
            for child in children[:-1]:
                try:
                    child.wait(60.0)
                except procs.ChildTimeout:
                    print(f"warning: {' '.join(child.cmd[1:4])} still running 60 s after the "
                          "timed process ended; stopped", file=sys.stderr, flush=True)
            if rc != 0:
                raise RuntimeError(f"the timed child exited {rc}:\n" + _describe(children))
            if result is not None and not Path(result).exists():
                raise RuntimeError(f"the timed child exited 0 without writing {result}:\n"
                                   + _describe(children))
            return rc
        finally:
            for child in children:
                child.stop()


def _describe(children) -> str:
    for child in children:
        child.stop()
    return "\n".join(child.describe() for child in children)


def run_one_node(node_cls):
    """Run one node of ``node_cls`` as this process's node (``run_nodes``); (status, node)."""
    from ibev_msgs_py.ros import run_nodes
    holder = {}

    def factory():
        holder["n"] = node_cls()
        return holder["n"]

    return run_nodes([factory], args=[sys.argv[0]], process=True), holder.get("n")


def _child(role: str, steps: int, out: str) -> int:
    rc, node = run_one_node(make_node(role, steps))
    if os.environ.get("IBEV_FLOOR_CPU"):  # diagnostics: CPU of this stand-in, all threads
        import resource
        ru = resource.getrusage(resource.RUSAGE_SELF)
        print(f"floor {role}: cpu {ru.ru_utime + ru.ru_stime:.2f} s", file=sys.stderr)
    if role == "plant" and node is not None and node.t_end is not None:
        Path(out).write_text(json.dumps({"per_step_s": (node.t_end - node.t_start) / steps}))
    return rc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--mode", choices=("composed", "processes"), default="composed")
    ap.add_argument("--timeout-s", type=float, default=900.0,
                    help="fail (stopping every stand-in) when the timed run takes longer")
    ap.add_argument("--child", choices=ROLES, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        return _child(a.child, a.steps, a.out)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    domain = int(os.environ.get("ROS_DOMAIN_ID", "169"))
    f = floor_composed if a.mode == "composed" else floor_processes
    per_step = f(a.steps, domain, a.timeout_s)
    print(json.dumps({"mode": a.mode, "steps": a.steps, "per_step_ms": per_step * 1e3}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
