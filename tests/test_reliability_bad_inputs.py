"""Reliability: bad messages to every subscriber are rejected and counted.

The whole loop (profile, plant, estimator, controller, energy_monitor; IMK-1, the
Luenberger observer and the PI law, which read the command, a 2 s uphill cycle with a grade,
200 steps) runs in one process, once clean and once with
an injector node that publishes, on every topic a node subscribes to, every bad kind that
applies: NaN, inf, huge values, wrong array lengths, unknown joints / missing labels,
off-grid, stale (before the origin) and duplicated stamps. The third run (without the
energy monitor, see below) sends stamps *ahead* of what the lock-step can deliver, the
``out_of_order`` case of a lock-step node.

Deterministic by construction, no timing:

* values are checked before stamps, so a value-bad message is rejected whatever its stamp
  and whenever it arrives (it carries the stamp of the step in progress: the most harmful
  one, except for commands, see below);
* a duplicate is an exact copy of a step the target has provably consumed (the plant
  published ``clock`` k, so every node has consumed step k-1 and the estimator command
  k-2); the monitor runs with a window longer than the run, so it calls a copy a
  duplicate whichever of the two copies it gets first (identical content);
* stale = stamp before the origin, off-grid = half a period off;
* the pre-start burst on ``plant/state`` (the estimator's x0) is counted before the plant
  may start: the injector subscribes to ``clock``, which the plant waits for, only then;
  the second burst starts once the first is counted everywhere (counters, not time);
* bursts: every node's throttle reads a test clock that the injector moves by 1000 s
  before each burst, so "one warning per burst" is counted exactly via a logger hook.

A value-bad *command* stamped with the step in progress would answer that step with the
held command (the documented hold semantics that keep a faulty controller from stalling
the lock-step), so value-bad commands carry the stamp of an already consumed step.

Why the ``out_of_order`` run has no energy monitor: the monitor (unchanged here) has no
lock-step horizon; it accepts a future stamp, and a far-future command would even let it
complete before the last genuine command.
"""

import io
import json
import math
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

rclpy = pytest.importorskip("rclpy")

from builtin_interfaces.msg import Time  # noqa: E402
from geometry_msgs.msg import TwistStamped, Vector3Stamped  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import BatteryState, JointState  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from ibev_msgs_py import contract as C  # noqa: E402
from ibev_msgs_py import convert, validate  # noqa: E402
from ibev_msgs_py import procs  # noqa: E402
from ibev_msgs_py.ros import (IbevNode, make_executor, matched_pubs,  # noqa: E402
                              matched_subs, print_input_summaries, spin_nodes)

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 100.0
DT = C.dt_ns_from_rate(RATE_HZ)
K_A, K_B = 30, 120  # clock steps that trigger the two bursts after the start
PROFILE, PLANT, ESTIMATOR, CONTROLLER, MONITOR = ("/profile", "/plant", "/estimator",
                                                  "/controller", "/energy_monitor")
LOOP_NODES = (PROFILE, PLANT, ESTIMATOR, CONTROLLER)

#: Who subscribes to what once the loop runs (sim mode, luenberger5 + pi, a cycle with a
#: grade).
#: ``plant/state``: the estimator listens only until it took x0 (the pre-start burst).
SUBSCRIBERS = {
    C.CLOCK: (PROFILE, MONITOR),
    C.JOINT_STATES: (ESTIMATOR, MONITOR),
    C.ESTIMATE: (CONTROLLER, MONITOR),
    C.SPEED_REFERENCE: (CONTROLLER, MONITOR),
    C.COMMAND: (PLANT, ESTIMATOR, MONITOR),
    C.GRADE_REFERENCE: (PLANT, MONITOR),
    C.PROFILE_END: (PLANT, ESTIMATOR, CONTROLLER, MONITOR),
    C.PLANT_STATE: (MONITOR,),
    C.BATTERY: (MONITOR,),
    C.MOTOR: (MONITOR,),
    C.VEHICLE_SPEED: (MONITOR,),
    C.PLANT_ENERGY: (MONITOR,),
}
PRESTART_STATE_SUBSCRIBERS = (ESTIMATOR, MONITOR)
TYPES = {C.CLOCK: Clock, C.JOINT_STATES: JointState, C.ESTIMATE: JointState,
         C.SPEED_REFERENCE: TwistStamped, C.COMMAND: Vector3Stamped,
         C.GRADE_REFERENCE: Vector3Stamped, C.PROFILE_END: Header, C.PLANT_STATE: JointState,
         C.BATTERY: BatteryState, C.MOTOR: Vector3Stamped, C.VEHICLE_SPEED: TwistStamped,
         C.PLANT_ENERGY: JointState}
#: Topics the injector listens to (for exact copies of genuine messages).
COPIED = (C.JOINT_STATES, C.ESTIMATE, C.SPEED_REFERENCE, C.COMMAND, C.GRADE_REFERENCE,
          C.PLANT_STATE, C.PROFILE_END)

NEG = -C.NS_PER_S  # a stamp one second before the origin: stale everywhere


def ns_time(ns: int) -> Time:
    sec, nsec = divmod(int(ns), C.NS_PER_S)
    return Time(sec=sec, nanosec=nsec)


def set_stamp(topic, msg, ns):
    t = ns_time(ns)
    if topic == C.CLOCK:
        msg.clock = t
    elif topic == C.PROFILE_END:
        msg.stamp = t
    else:
        msg.header.stamp = t
    return msg


def clone(msg):
    return deserialize_message(serialize_message(msg), type(msg))


class CountingLogger:
    """Wraps an rclpy logger: counts the rejection warnings (the monitor's hook)."""

    def __init__(self, inner, lines):
        self.inner, self.lines = inner, lines

    def warning(self, text, **kw):
        self.lines.append(text)
        return self.inner.warning(text, **kw)

    def __getattr__(self, name):
        return getattr(self.inner, name)


class Injector(IbevNode):
    """Publishes the bad messages of one run and books what each subscriber must count."""

    def __init__(self, mode, n_steps, labels, nodes, fake_time, **kw):
        super().__init__("injector", **kw)
        self.mode, self.n, self.labels, self.nodes, self.fake = mode, n_steps, labels, nodes, \
            fake_time
        self.monitor = nodes.get(MONITOR)
        self.records = []  # (burst, topic, what, {node: reason or None})
        self.bursts_done = []
        self.genuine = {t: {} for t in COPIED}
        self.clock_k = -1
        self.end_queue = []
        self.pubs = {t: self.pub(TYPES[t], t) for t in SUBSCRIBERS}
        copy_subs = {t: self.sub(TYPES[t], t, lambda msg, t=t: self._keep(t, msg))
                     for t in COPIED}
        checks = []
        for t, pub in self.pubs.items():
            subs = PRESTART_STATE_SUBSCRIBERS if t == C.PLANT_STATE else SUBSCRIBERS[t]
            want = len(self._present(subs)) + (t in COPIED)  # + our own subscription
            checks.append((f"{want} subscriber(s) of {t}", matched_subs(pub, want)))
        # Our readers must have matched the genuine writers too before the loop may start
        # (it waits for our clock subscription, armed after this): a writer that has matched
        # a reader the reader side does not know yet gets its samples there only after a
        # heartbeat period, and a burst would then find no genuine copy to send.
        for t, sub in copy_subs.items():
            want = 1 + (t in self.pubs)  # the genuine writer, + our own
            checks.append((f"our {t} reader matched {want} writer(s)", matched_pubs(sub, want)))
        self.when_ready(checks, self._prestart, 60.0)

    # -- bookkeeping -------------------------------------------------------------
    def _present(self, subs):
        return tuple(s for s in subs if s in self.nodes)

    def _inject(self, burst, topic, msg, what, reason, subs=None, **override):
        """Publish ``msg``; every present subscriber must count ``reason`` (or override)."""
        subs = self._present(SUBSCRIBERS[topic] if subs is None else subs)
        expect = {s: override.get(s.strip("/"), reason) for s in subs}
        self.records.append((burst, topic, what, expect))
        self.pubs[topic].publish(msg)

    def expected(self, bursts=None):
        out = {}
        for burst, topic, _, expect in self.records:
            if bursts is not None and burst not in bursts:
                continue
            for node, reason in expect.items():
                if reason is not None:
                    per = out.setdefault(node, {}).setdefault(topic, {})
                    per[reason] = per.get(reason, 0) + 1
        return out

    def actual(self, node):
        if node == MONITOR:
            return {t: dict(r) for t, r in self.monitor.core.rejected.items()}
        return self.nodes[node].inputs.counts()

    def counted(self):
        """Every subscriber counted every rejection injected so far (exactly)."""
        exp = self.expected()
        return all(self.actual(n) == exp.get(n, {}) for n in self.nodes)

    # -- genuine copies ----------------------------------------------------------
    def _keep(self, topic, msg):
        stamp = validate.stamp_of(topic, msg)
        if stamp is None or stamp < 0 or stamp % DT:
            return
        if topic == C.PROFILE_END:
            if stamp == (self.n - 1) * DT:
                self.genuine[topic].setdefault(0, clone(msg))
            return
        k = stamp // DT
        if k > self.clock_k + 1:
            return  # one of our "ahead" messages
        try:
            _, vals = validate.decode(topic, msg)
        except validate.Rejected:
            return  # one of ours
        if topic in (C.ESTIMATE, C.PLANT_STATE) and tuple(vals) != self.labels:
            return
        self.genuine[topic].setdefault(k, clone(msg))

    def copy_of(self, topic, bound):
        steps = [k for k in self.genuine[topic] if k <= bound]
        assert steps, f"no genuine {topic} at or before step {bound} to copy"
        j = max(steps)
        return j, clone(self.genuine[topic][j])

    # -- bursts --------------------------------------------------------------------
    def _prestart(self):
        self.fake[0] = 0.0
        if self.mode == "bad":
            self._burst_p()
        else:
            msg = convert.labelled_to_msg(5 * DT, self.labels, self._x())
            self._inject("P", C.PLANT_STATE, msg, "x0 ahead (step 5)", "out_of_order",
                         subs=PRESTART_STATE_SUBSCRIBERS)
        self.bursts_done.append("P")
        # only now may the plant start: it waits for our clock subscription
        self.when_ready([("the pre-start burst counted", self.counted)], self._arm_clock, 60.0)

    def _arm_clock(self):
        self.sub(Clock, C.CLOCK, self._on_clock)

    def _on_clock(self, msg):
        t = convert.clock_from_msg(msg)
        if t < 0 or t % DT or t // DT != self.clock_k + 1:
            return  # one of ours
        self.clock_k = k = t // DT
        if "A" not in self.bursts_done and k >= K_A:
            self.fake[0] = 1000.0
            (self._burst_a if self.mode == "bad" else self._burst_ahead)(k)
            self.bursts_done.append("A")
        elif self.end_queue:
            if self.counted() and self._have_the_end():
                msg, what, reason, override = self.end_queue.pop(0)
                self._inject("A", C.PROFILE_END, msg, what, reason, **override)
        elif (self.mode == "bad" and "A" in self.bursts_done and "B" not in self.bursts_done
              and k >= K_B and self.counted()):
            self.fake[0] = 2000.0
            self._burst_b(k)
            self.bursts_done.append("B")

    def _have_the_end(self):
        """Every end subscriber took the genuine end (a depth-1 queue would drop it)."""
        n = self.nodes
        return (n[PLANT].end_stamp_ns is not None and n[ESTIMATOR].end_stamp is not None
                and n[CONTROLLER].end_stamp is not None
                and (self.monitor is None or self.monitor.core.end_k is not None))

    def _x(self):
        return [0.9 if n.startswith("soc") else 0.0 for n in self.labels]

    def _burst_p(self):
        """x0 of the estimator (plant/state before step 0): values, labels, stamps."""
        subs = PRESTART_STATE_SUBSCRIBERS
        nan, inf, huge = list(self._x()), list(self._x()), list(self._x())
        nan[0], inf[1], huge[0] = math.nan, math.inf, 1e16
        for what, vals, reason in (("NaN", nan, "nonfinite"), ("inf", inf, "nonfinite"),
                                   ("huge", huge, "range")):
            self._inject("P", C.PLANT_STATE, convert.labelled_to_msg(0, self.labels, vals),
                         f"x0 {what} @0", reason, subs=subs)
        short = convert.labelled_to_msg(0, self.labels, self._x())
        short.position = list(short.position)[:-1]
        self._inject("P", C.PLANT_STATE, short, "x0 wrong length @0", "length", subs=subs)
        # a valid vector without the design labels: the estimator cannot use it; the monitor
        # (any labels) judges its stamp, before the origin
        other = convert.labelled_to_msg(0, [f"{n}_other" for n in self.labels], self._x())
        set_stamp(C.PLANT_STATE, other, NEG)
        self._inject("P", C.PLANT_STATE, other, "x0 missing labels @-1 s", "unknown_joint",
                     subs=subs, energy_monitor="stale")
        self._inject("P", C.PLANT_STATE, convert.labelled_to_msg(DT // 2, self.labels, self._x()),
                     "x0 off grid", "off_grid", subs=subs)
        good = convert.labelled_to_msg(0, self.labels, self._x())
        self._inject("P", C.PLANT_STATE, set_stamp(C.PLANT_STATE, good, NEG), "x0 @-1 s",
                     "stale", subs=subs)

    def _stamp_kinds(self, burst, topic, bound):
        """off-grid, stale and duplicate versions of a genuine message of a consumed step."""
        j, msg = self.copy_of(topic, bound)
        self._inject(burst, topic, set_stamp(topic, clone(msg), j * DT + DT // 2),
                     f"copy of {j} off grid", "off_grid")
        self._inject(burst, topic, set_stamp(topic, clone(msg), NEG), f"copy of {j} @-1 s",
                     "stale")
        self._inject(burst, topic, msg, f"exact copy of {j}", "duplicate")

    def _burst_a(self, k):
        now = k * DT
        # clock (profile): no values, stamps only
        for what, ns, reason in (("off grid", (k - 1) * DT + DT // 2, "off_grid"),
                                 ("@-1 s", NEG, "stale"), (f"copy of {k - 1}", (k - 1) * DT,
                                                           "duplicate")):
            self._inject("A", C.CLOCK, set_stamp(C.CLOCK, Clock(), ns), f"clock {what}", reason)
        # joint states (estimator): values at the step in progress, then stamps
        _, js = self.copy_of(C.JOINT_STATES, k - 1)
        for what, edit, reason in (
                ("motor velocity NaN", lambda m: m.velocity.__setitem__(0, math.nan),
                 "nonfinite"),
                ("motor velocity inf", lambda m: m.velocity.__setitem__(0, math.inf),
                 "nonfinite"),
                ("motor velocity 1e6", lambda m: m.velocity.__setitem__(0, 1e6), "range"),
                ("1 velocity for 2 joints", lambda m: setattr(m, "velocity", [1.0]), "length"),
                ("joint 'tail'", lambda m: setattr(m, "name", ["motor", "tail"]),
                 "unknown_joint")):
            m = set_stamp(C.JOINT_STATES, clone(js), now)
            edit(m)
            self._inject("A", C.JOINT_STATES, m, f"{what} @{k}", reason)
        self._stamp_kinds("A", C.JOINT_STATES, k - 1)
        # estimate (controller)
        _, est = self.copy_of(C.ESTIMATE, k - 1)
        for what, edit, reason in (
                ("NaN", lambda m: m.position.__setitem__(0, math.nan), "nonfinite"),
                ("variance inf", lambda m: m.velocity.__setitem__(0, math.inf), "nonfinite"),
                ("1e16", lambda m: m.position.__setitem__(0, 1e16), "range"),
                ("one position short", lambda m: setattr(m, "position",
                                                         list(m.position)[:-1]), "length")):
            m = set_stamp(C.ESTIMATE, clone(est), now)
            edit(m)
            self._inject("A", C.ESTIMATE, m, f"estimate {what} @{k}", reason)
        other = set_stamp(C.ESTIMATE, clone(est), NEG)
        other.name = [f"{n}_other" for n in other.name]
        self._inject("A", C.ESTIMATE, other, "estimate without the design labels @-1 s",
                     "unknown_joint", energy_monitor="stale")
        self._stamp_kinds("A", C.ESTIMATE, k - 1)
        # speed reference (controller)
        for what, v, reason in (("NaN", math.nan, "nonfinite"), ("-inf", -math.inf, "nonfinite"),
                                ("1e9 m/s", 1e9, "range")):
            self._inject("A", C.SPEED_REFERENCE, convert.speed_to_msg(now, v),
                         f"reference {what} @{k}", reason)
        self._stamp_kinds("A", C.SPEED_REFERENCE, k - 1)
        # command (plant, estimator): value-bad ones carry a consumed step's stamp (k-2)
        j, cmd = self.copy_of(C.COMMAND, k - 2)
        for what, edit, reason in (
                ("u_c NaN", lambda m: setattr(m.vector, "x", math.nan), "nonfinite"),
                ("u_c inf", lambda m: setattr(m.vector, "x", math.inf), "nonfinite"),
                ("u_c 5", lambda m: setattr(m.vector, "x", 5.0), "range"),
                ("integrator NaN", lambda m: setattr(m.vector, "z", math.nan), "nonfinite")):
            m = clone(cmd)
            edit(m)
            self._inject("A", C.COMMAND, m, f"command {what} @{j}", reason)
        self._stamp_kinds("A", C.COMMAND, k - 2)
        # grade (plant)
        for what, g, reason in (("NaN", math.nan, "nonfinite"), ("5", 5.0, "range")):
            self._inject("A", C.GRADE_REFERENCE, convert.grade_to_msg(now, g),
                         f"grade {what} @{k}", reason)
        self._stamp_kinds("A", C.GRADE_REFERENCE, k - 1)
        # end of the cycle (plant, estimator, controller): sent once, latched with depth 1,
        # so one at a time (a second one published before the first is taken replaces it)
        _, end = self.copy_of(C.PROFILE_END, 0)
        self.end_queue = [
            (set_stamp(C.PROFILE_END, clone(end), (self.n - 1) * DT + DT // 2), "end off grid",
             "off_grid", {}),
            (set_stamp(C.PROFILE_END, clone(end), NEG), "end @-1 s", "stale", {}),
            # an exact second end: the nodes take the end once; the monitor re-reads the same
            # end step (not counted there)
            (end, "exact copy of the end", "duplicate", {"energy_monitor": None})]
        # plant/state after x0: only the monitor listens
        j, st = self.copy_of(C.PLANT_STATE, k - 1)
        m = set_stamp(C.PLANT_STATE, clone(st), now)
        m.position[0] = math.nan
        self._inject("A", C.PLANT_STATE, m, f"state NaN @{k}", "nonfinite")
        self._inject("A", C.PLANT_STATE, st, f"exact copy of state {j}", "duplicate")
        # the monitor's own inputs
        self._inject("A", C.BATTERY, convert.battery_to_msg(now, 72.0, 1.0, 2.0),
                     f"SOC 2 @{k}", "range")
        self._inject("A", C.MOTOR, convert.motor_to_msg(now, math.nan, 1.0, 72.0),
                     f"i_m NaN @{k}", "nonfinite")
        self._inject("A", C.VEHICLE_SPEED, convert.speed_to_msg(now, 1e9), f"1e9 m/s @{k}",
                     "range")
        self._inject("A", C.PLANT_ENERGY, convert.energy_to_msg(now + DT, {"E4_J": math.nan}),
                     f"E4 NaN @{k + 1}", "nonfinite")

    def _burst_b(self, k):
        """A second, smaller burst: one more warning per node."""
        self._inject("B", C.CLOCK, set_stamp(C.CLOCK, Clock(), NEG), "clock @-1 s", "stale")
        _, js = self.copy_of(C.JOINT_STATES, k - 1)
        m = set_stamp(C.JOINT_STATES, clone(js), k * DT)
        m.velocity[0] = math.nan
        self._inject("B", C.JOINT_STATES, m, f"motor velocity NaN @{k}", "nonfinite")
        self._inject("B", C.SPEED_REFERENCE, convert.speed_to_msg(k * DT, math.nan),
                     f"reference NaN @{k}", "nonfinite")
        j, cmd = self.copy_of(C.COMMAND, k - 2)
        cmd.vector.x = math.nan
        self._inject("B", C.COMMAND, cmd, f"command u_c NaN @{j}", "nonfinite")

    def _burst_ahead(self, k):
        """Stamps beyond the one step the lock-step can deliver (never genuine: after the
        end of the cycle), on every topic a loop node subscribes to."""
        far = (self.n + 50) * DT
        self._inject("A", C.CLOCK, convert.clock_to_msg(far), "clock after the end",
                     "out_of_order")
        for topic, bound in ((C.JOINT_STATES, k - 1), (C.ESTIMATE, k - 1),
                             (C.SPEED_REFERENCE, k - 1), (C.COMMAND, k - 2),
                             (C.GRADE_REFERENCE, k - 1)):
            _, msg = self.copy_of(topic, bound)
            self._inject("A", topic, set_stamp(topic, msg, far), f"{topic} after the end",
                         "out_of_order")


# ------------------------------------------------------------------------------ harness
CYCLE = """# test cycle: 0 -> 15 km/h in 1 s, 2 % uphill, held 1 s
time_s,speed_kmh,grade_frac
0,0,0.0
1,15,0.02
2,15,0.02
"""


def _with_injector(block, name):
    """The matched-subscriber counts a node waits for, plus the injector's subscriptions."""
    from ibev_plant.node import parse_expect
    if name == "plant":
        expect = parse_expect(block["expect"])
        for t in (C.CLOCK, C.JOINT_STATES, C.PLANT_STATE):
            expect[t] += 1
        block["expect"] = ",".join(f"{t}={n}" for t, n in expect.items())
    elif name == "profile":
        block["expected_subscribers"] += 1  # reference/speed
        block["expected_end_subscribers"] += 1
    elif name in ("estimator", "controller"):
        block["expected_subscribers"] += 1  # estimator/state, control/command


def run_loop(base: Path, mode: str):
    """One run of the loop: ``clean``, ``bad`` (with the monitor) or ``ahead`` (without)."""
    from ibev_energy.monitor import composed

    run_dir = base / mode
    run_dir.mkdir()
    monitor = mode != "ahead"
    # a pair that reads control/command (the paper's pair and the default read plant/motor):
    # every loop topic then has a node subscriber to inject into
    run = composed.plan("IMK-1", str(base / "uphill.csv"), "luenberger5", RATE_HZ, False, 0,
                        base / "linear_model.json", run_dir,
                        defaults=ROOT / "config" / "run_defaults.yaml", monitor=monitor,
                        controller="pi")
    blocks = {name: dict(block) for name, block in run.params.items()}
    if mode != "clean":
        for name, block in blocks.items():
            _with_injector(block, name)
    if monitor:
        # a window longer than the run: a copy of a step is a duplicate, never "finalised"
        blocks["energy_monitor"].update(window_steps=10**6, warn_quiet_s=3600.0)
    ctx = rclpy.Context()
    domain, lock = procs.hold_ros_domain()
    rclpy.init(context=ctx, domain_id=domain)
    fake = [0.0]
    warnings = {}
    try:
        nodes = {node.get_fully_qualified_name(): node for node in
                 composed.build_nodes(run, overrides=blocks, context=ctx).values()}
        for fqn, node in nodes.items():
            lines = warnings.setdefault(fqn, [])
            if fqn == MONITOR:
                logger = CountingLogger(node.get_logger(), lines)
                node.get_logger = lambda logger=logger: logger
            else:
                inner = node.inputs.log
                node.inputs.log = lambda text, lines=lines, inner=inner: (lines.append(text),
                                                                           inner(text))
                node.inputs.now_s = lambda: fake[0]
        labels = tuple(json.loads((base / "linear_model.json").read_text())["state_names"])
        injector = (Injector(mode, run.n_steps, labels, nodes, fake, context=ctx)
                    if mode != "clean" else None)
        ex = make_executor("events", context=ctx)
        for node in list(nodes.values()) + ([injector] if injector else []):
            ex.add_node(node)
        finished = spin_nodes(list(nodes.values()), ex, timeout_s=600.0)
        buf = io.StringIO()
        print_input_summaries([nodes[n] for n in LOOP_NODES], buf)
        out = SimpleNamespace(
            mode=mode, run_dir=run_dir, n_steps=run.n_steps, finished=finished,
            failures={n: node.failure for n, node in nodes.items() if node.failure},
            injector_failure=injector.failure if injector else None,
            counts={n: nodes[n].inputs.counts() for n in LOOP_NODES},
            plant_energy=dict(nodes[PLANT].core.energy), summaries=buf.getvalue(),
            warnings={n: [w for w in lines if w.startswith("rejected ")]
                      for n, lines in warnings.items()},
            expected=injector.expected() if injector else {},
            records=list(injector.records) if injector else [],
            bursts=list(injector.bursts_done) if injector else [])
        ex.shutdown()
        for node in list(nodes.values()) + ([injector] if injector else []):
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
        lock.close()
    if monitor:
        out.report = json.loads((run_dir / "report.json").read_text())
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory, imk1_linear_model):
    base = tmp_path_factory.mktemp("bad_inputs")
    (base / "uphill.csv").write_text(CYCLE)
    shutil.copy(imk1_linear_model, base / "linear_model.json")
    return {mode: run_loop(base, mode) for mode in ("clean", "bad", "ahead")}


def _nan_safe(d):
    return {k: repr(v) for k, v in d.items()}


REPORT_KEYS = ("duration_s", "distance_km", "J1", "J2", "J3", "J4", "E1_V2s", "E2_Wh", "E3_Wh",
               "E4_Wh", "E4_traction_Wh", "E4_regen_Wh", "friction_brake_Wh", "Wh_per_km",
               "soc_start", "soc_end", "soc_change", "speed_rmse_kmh", "speed_max_err_kmh",
               "saturated_s", "steps", "last_step", "end_step", "missing_steps",
               "energy_source", "complete")


# ------------------------------------------------------------------------------ tests
@pytest.mark.parametrize("mode", ["clean", "bad", "ahead"])
def test_every_node_finishes_and_none_fails(runs, mode):
    r = runs[mode]
    assert r.finished, f"{mode}: the loop did not finish"
    assert r.failures == {} and r.injector_failure is None
    if mode != "clean":
        assert r.bursts == (["P", "A", "B"] if mode == "bad" else ["P", "A"])


def test_each_node_counts_exactly_what_was_injected(runs):
    r = runs["bad"]
    assert r.counts == {n: r.expected.get(n, {}) for n in LOOP_NODES}
    assert r.report["rejected"] == r.expected[MONITOR]
    assert r.report["rejected_total"] == sum(sum(v.values())
                                             for v in r.expected[MONITOR].values())
    # every kind reached every subscriber it applies to
    kinds = {(t, reason) for n in LOOP_NODES for t, rs in r.counts[n].items() for reason in rs}
    for topic, reasons in {
        C.CLOCK: {"off_grid", "stale", "duplicate"},
        C.JOINT_STATES: {"nonfinite", "range", "length", "unknown_joint", "off_grid", "stale",
                         "duplicate"},
        C.PLANT_STATE: {"nonfinite", "range", "length", "unknown_joint", "off_grid", "stale"},
        C.ESTIMATE: {"nonfinite", "range", "length", "unknown_joint", "off_grid", "stale",
                     "duplicate"},
        C.SPEED_REFERENCE: {"nonfinite", "range", "off_grid", "stale", "duplicate"},
        C.COMMAND: {"nonfinite", "range", "off_grid", "stale", "duplicate"},
        C.GRADE_REFERENCE: {"nonfinite", "range", "off_grid", "stale", "duplicate"},
        C.PROFILE_END: {"off_grid", "stale", "duplicate"},
    }.items():
        assert {(topic, x) for x in reasons} <= kinds, topic
    # the clean run rejected nothing
    clean = runs["clean"]
    assert clean.counts == {n: {} for n in LOOP_NODES} and clean.report["rejected_total"] == 0


def test_out_of_order_stamps_ahead_of_the_lock_step_are_rejected(runs):
    r = runs["ahead"]
    assert r.counts == {n: r.expected.get(n, {}) for n in LOOP_NODES}
    assert r.counts == {
        PROFILE: {C.CLOCK: {"out_of_order": 1}},
        PLANT: {C.COMMAND: {"out_of_order": 1}, C.GRADE_REFERENCE: {"out_of_order": 1}},
        ESTIMATOR: {C.COMMAND: {"out_of_order": 1}, C.JOINT_STATES: {"out_of_order": 1},
                    C.PLANT_STATE: {"out_of_order": 1}},
        CONTROLLER: {C.ESTIMATE: {"out_of_order": 1}, C.SPEED_REFERENCE: {"out_of_order": 1}},
    }


def test_energies_are_those_of_the_clean_run(runs):
    clean, bad, ahead = runs["clean"], runs["bad"], runs["ahead"]
    assert clean.report["complete"] is True and clean.report["steps"] == clean.n_steps
    assert {k: bad.report[k] for k in REPORT_KEYS} == {k: clean.report[k] for k in REPORT_KEYS}
    # the plant's own books (float64, every label) agree bit for bit, in all three runs
    assert _nan_safe(bad.plant_energy) == _nan_safe(clean.plant_energy)
    assert _nan_safe(ahead.plant_energy) == _nan_safe(clean.plant_energy)
    assert clean.plant_energy["E4_J"] > 0.0


def test_bag_holds_every_step_once_plus_the_rejected_injections(runs):
    from ibev_energy.monitor import analyse
    from ibev_energy.monitor import bag as bagio

    r = runs["bad"]
    rep, n = r.report, r.n_steps
    injected = {}
    for _, topic, _, _ in r.records:
        injected[topic] = injected.get(topic, 0) + 1
    counts = bagio.topic_counts(r.run_dir / "bag")
    for t in C.loop_topics():
        # one accepted message per step per loop topic (the genuine publishers' steps)
        assert rep["messages"][t.name] == n, t.name
        assert counts["/" + t.name] == n + injected.get(t.name, 0), t.name
    assert counts["/" + C.PROFILE_END] == 1 + injected[C.PROFILE_END]
    assert rep["missing_steps"] == 0
    assert rep["duplicate_steps"] == sum(v.get("duplicate", 0)
                                         for v in r.expected[MONITOR].values())
    # the bag alone reproduces the live report, rejections included
    again = json.loads(analyse.dumps(analyse.analyse_bag(r.run_dir / "bag")[0]))
    assert {k: v for k, v in again.items() if k not in ("bag_reader", "bag_truncated")} == rep


def test_one_warning_per_burst(runs):
    bad, ahead = runs["bad"], runs["ahead"]
    # bad: estimator P, A, B; the other loop nodes A, B; the monitor (quiet 3600 s) one
    assert {n: len(w) for n, w in bad.warnings.items()} == {
        PROFILE: 2, PLANT: 2, ESTIMATOR: 3, CONTROLLER: 2, MONITOR: 1}
    assert "previous burst" in bad.warnings[ESTIMATOR][1]  # it says what it did not log
    assert {n: len(w) for n, w in ahead.warnings.items()} == {
        PROFILE: 1, PLANT: 1, ESTIMATOR: 2, CONTROLLER: 1}
    assert all(not w for w in runs["clean"].warnings.values())


def test_the_nodes_input_counts_reach_the_report_on_the_bus(runs):
    """Every loop node's counters come on run/input_counts into report.json (and the bag,
    which reproduces them: test_bag_holds_every_step_once_plus_the_rejected_injections)."""
    for mode in ("clean", "bad"):
        r = runs[mode]
        rep = r.report
        assert rep["input_rejections"] == {n: r.expected.get(n, {}) for n in LOOP_NODES}, mode
        assert rep["input_rejections_total"] == sum(
            sum(v.values()) for n in LOOP_NODES for v in r.expected.get(n, {}).values())
        assert rep["input_counts_missing"] == [] and rep["input_rejections_malformed"] == 0
        # the log line each node prints says the same
        logged = {}
        for line in r.summaries.splitlines():
            assert line.startswith("IBEV_INPUTS {"), line
            rec = json.loads(line[len("IBEV_INPUTS "):])
            logged[rec["node"]] = rec["rejected"]
        assert logged == rep["input_rejections"]
    assert runs["bad"].report["input_rejections_total"] > 0


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_stopped_node_process_prints_its_counts(sig, ros_env, ros_context):
    """The ``plant`` console script, stopped by a signal before the run starts, prints its
    IBEV_INPUTS line (exit 0) with the bad command it got."""
    import signal
    import time

    from ibev_msgs_py.ros import topic_qos
    plant = procs.Child([Path(sys.executable).parent / "plant", "--ros-args", "-p",
                         "ready_timeout_s:=600.0"], env=ros_env(PYTHONUNBUFFERED=1),
                        name="plant", merge_stderr=True)
    node = rclpy.create_node("bad_controller", context=ros_context)
    try:
        pub = node.create_publisher(Vector3Stamped, C.COMMAND, topic_qos(C.COMMAND))
        deadline = time.monotonic() + 300.0
        while pub.get_subscription_count() < 1:
            assert time.monotonic() < deadline and plant.running(), \
                "plant not matched\n" + plant.describe()
            time.sleep(0.01)  # polling a count, not waiting for an effect
        pub.publish(convert.command_to_msg(0, math.nan, 0.0, 0.0))
        while "rejected control/command: nonfinite" not in plant.stdout:
            assert time.monotonic() < deadline and plant.running(), plant.describe()
            time.sleep(0.01)
        plant.signal(getattr(signal, sig))
        assert plant.wait(120.0) == 0, plant.describe()
    finally:
        plant.stop()
        node.destroy_node()
    lines = [ln for ln in plant.stdout.splitlines() if ln.startswith("IBEV_INPUTS ")]
    assert len(lines) == 1
    assert json.loads(lines[0][len("IBEV_INPUTS "):]) == {
        "node": "/plant", "rejected": {C.COMMAND: {"nonfinite": 1}}, "rejected_total": 1}
