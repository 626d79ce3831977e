"""``energy_monitor`` node: live energy indices, the run's bag and ``report.json``.

Thin: parameters -> :class:`MonitorNodeParams`; every contract loop topic and
``reference/end`` is subscribed raw, written verbatim into the bag
(:class:`ibev_energy.monitor.bag.BagRecorder`) and decoded
(:class:`ibev_msgs_py.wire.WireDecoder`) for the pure core
(:class:`ibev_energy.monitor.monitor_core.RunMonitor`) that ``ibev-analyse`` replays the bag
through, so the bag alone reproduces the report. Flow control (``energy/ack``), the end of a
run (every topic at its last step, or :data:`END_GRACE_S`), the time master gone, and
shutdown are described in docs/ros_runtime.md.
"""

from __future__ import annotations

import importlib
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.serialization import serialize_message
from std_msgs.msg import Header

from ibev_energy.monitor import bag as bagio
from ibev_energy.monitor.monitor_core import BurstThrottle, MonitorConfig, RunMonitor
from ibev_msgs_py import contract, convert, provenance
from ibev_msgs_py.wire import WireDecoder
from ibev_msgs_py.jsonio import write_json_atomic
from ibev_msgs_py.ros import (IbevNode, TIME_MODES, param, qos_profile, run_nodes, topic_qos,
                              validate_fields)

#: Keys of the live ``energy/indices`` status.
#: History depth of the monitor's subscriptions in realtime mode (``queue_depth`` 0): 10 s
#: of lag at 100 Hz before a sample is dropped. Measured RSS of a monitor node: see
#: docs/ros_runtime.md.
REALTIME_QUEUE_DEPTH = 1000
#: Period of the check for the time master's writers (s, steady clock).
TIME_MASTER_CHECK_S = 0.25
#: Longest wait (steady clock) after the end of the run for the last step of the other
#: topics, which can arrive after the final books; what has not come by then is missing.
END_GRACE_S = 2.0
#: realtime: the monitor fails when loop messages have waited this long (steady clock) for
#: ``plant/start``. Assumed: 60 s, the other nodes' default ``ready_timeout_s``.
START_TIMEOUT_S = 60.0

INDEX_KEYS = ("J1", "J2", "J3", "J4", "E1_V2s", "E2_Wh", "E3_Wh", "E4_Wh", "E4_traction_Wh",
              "E4_regen_Wh", "friction_brake_Wh", "distance_km", "soc_end", "steps",
              "last_step", "missing_steps", "duplicate_steps", "rejected_total",
              "messages_total", "energy_source", "complete")


def progress_fields(rep: Dict[str, Any], dt_s: float, state: str) -> Dict[str, Any]:
    """The live progress of a run (``progress.json``): steps taken, simulated seconds, the
    planned end once ``reference/end`` arrived (else None), and the energy so far."""
    last = rep.get("last_step")
    end = rep.get("end_step")
    last = -1 if last is None else int(last)
    return {"state": state, "last_step": last, "end_step": None if end is None else int(end),
            "sim_s": (last + 1) * dt_s,
            "end_s": None if end is None else (int(end) + 1) * dt_s,
            "E4_Wh": rep.get("E4_Wh"), "missing_steps": rep.get("missing_steps")}


def _plain_name(field: str, value: str) -> None:
    if not value or value in (".", "..") or "/" in value or "\\" in value or "\0" in value:
        raise ValueError(f"{field}: {value!r} is not accepted; accepted: a plain file name "
                         f"inside run_dir (no '/', not '.' or '..')")


@dataclass(frozen=True)
class MonitorNodeParams:
    """Parameters of the energy monitor node."""

    run_dir: str = param("", "run directory, created if missing: the only place this node "
                         "writes", read_only=True)
    bag_name: str = param("bag", "bag directory name inside run_dir (must not exist)",
                          read_only=True)
    report_name: str = param("report.json", "report file name inside run_dir", read_only=True)
    progress_name: str = param("progress.json", "live progress file inside run_dir, rewritten "
                               "with every energy/indices (what run_cycle.sh prints)",
                               read_only=True)
    model: str = param("", "scenario: model (copied into the report and bag)", read_only=True)
    design_model: str = param("", "scenario: design model", read_only=True)
    plant: str = param("", "scenario: plant model", read_only=True)
    cycle: str = param("", "scenario: drive cycle (default: reference/end frame_id)",
                       read_only=True)
    estimator: str = param("", "scenario: estimator", read_only=True)
    controller: str = param("", "scenario: controller", read_only=True)
    noise: bool = param(False, "scenario: measurement noise on", read_only=True)
    seed: int = param(0, "scenario: noise seed", read_only=True)
    vehicle_path: str = param("", "vehicle parameter file of the plant (the plant's "
                              "params_path), for the drive-quality road load and rated power; "
                              "empty: the plant model's default set", read_only=True)
    code_commit: str = param("", "provenance: commit of the code that planned the run (empty: "
                             "this node's own checkout)", read_only=True)
    code_dirty: str = param("", "provenance: 'true' if that checkout had changes, 'false' if "
                            "not, empty: unknown", choices=("", "true", "false"),
                            read_only=True)
    package_versions: str = param("", "provenance: name=version list of the planning process",
                                  read_only=True)
    params_sha256: str = param("", "provenance: SHA-256 of the run's resolved parameters "
                               "(empty: of this node's scenario parameters)", read_only=True)
    rate_hz: float = param(100.0, "expected control rate (Hz); fixes the step grid",
                           lo=1.0, hi=10000.0, read_only=True)
    time_mode: str = param("sim", "sim: step 0 at stamp 0; realtime: step 0 at t_0 of "
                           "plant/start (a driver's clock)", choices=TIME_MODES, read_only=True)
    publish_period_s: float = param(1.0, "energy/indices period (s, wall clock)",
                                    lo=0.01, hi=3600.0)
    flush_period_s: float = param(1.0, "bag chunk flush period (s, wall clock); bounds what "
                                  "a killed monitor loses", lo=0.01, hi=3600.0)
    window_steps: int = param(0, "steps held pending before finalising (0: one second of "
                              "steps, at least 20)", lo=0, hi=10_000_000)
    warn_quiet_s: float = param(2.0, "a rejection after this long without one starts a new "
                                "burst (one warning per burst)", lo=0.01, hi=3600.0)
    ack_period_steps: int = param(10, "sim: publish energy/ack (flow control) every this many "
                                  "steps of plant/energy taken; must not exceed the plant's "
                                  "ack_window_steps", lo=1,
                                  hi=contract.LOOP_QOS.depth - 1, read_only=True)
    fast_decode: bool = param(True, "decode the loop topics from their CDR bytes "
                              "(ibev_msgs_py.wire; same values and rejections); false: "
                              "rosbags decoder + validate.decode for every message",
                              read_only=True)
    input_nodes: str = param("", "comma-separated names of the nodes (in this node's "
                             "namespace) whose run/input_counts the end of a run awaits, "
                             "at most END_GRACE_S (composed plan sets them); empty: none",
                             read_only=True)
    await_publishers: str = param("", "sim: comma-separated topics (relative) whose "
                                  "publishers this node's subscriptions must have matched "
                                  "before it offers energy/ack, which the plant's start "
                                  "waits for: no sample of theirs goes out before this node "
                                  "can take it (the planner sets the run's loop topics); "
                                  "empty: no wait", read_only=True)
    queue_depth: int = param(0, "history depth of each recorded subscription; 0: the "
                             f"contract's {contract.LOOP_QOS.depth} in sim mode (flow control "
                             f"bounds the lag), {REALTIME_QUEUE_DEPTH} in realtime mode (a "
                             "driver cannot wait)", lo=0, hi=100_000, read_only=True)

    def __post_init__(self):
        validate_fields(self)
        if not self.run_dir:
            raise ValueError("run_dir: '' is not accepted; accepted: an existing directory")
        if Path(self.run_dir).exists() and not Path(self.run_dir).is_dir():
            raise ValueError(f"run_dir: {self.run_dir!r} exists and is not a directory; "
                             "accepted: a directory, or a path to create one at")
        _plain_name("bag_name", self.bag_name)
        _plain_name("report_name", self.report_name)
        _plain_name("progress_name", self.progress_name)
        for name in self.input_node_names():
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
                raise ValueError(f"input_nodes: {name!r} in {self.input_nodes!r} is not "
                                 "accepted; accepted: node names (letters, digits, '_'; not "
                                 "starting with a digit), comma-separated, in this node's "
                                 "namespace")

    def input_node_names(self) -> Tuple[str, ...]:
        """The names of ``input_nodes``."""
        return tuple(n.strip() for n in self.input_nodes.split(",") if n.strip())

    def history_depth(self) -> int:
        """The depth of the recorded subscriptions (``queue_depth``, 0 resolved by mode)."""
        if self.queue_depth:
            return int(self.queue_depth)
        return contract.LOOP_QOS.depth if self.time_mode == "sim" else REALTIME_QUEUE_DEPTH

    def scenario(self) -> Dict[str, Any]:
        """The run's scenario and provenance (copied into the report and the bag)."""
        sc = {"model": self.model or None, "design_model": self.design_model or None,
              "plant": self.plant or None, "cycle": self.cycle or None,
              "estimator": self.estimator or None, "controller": self.controller or None,
              "noise": bool(self.noise), "seed": int(self.seed)}
        if self.code_commit or self.params_sha256:  # planned: the planner's provenance
            sc.update(code_commit=self.code_commit,
                      code_dirty={"true": True, "false": False}.get(self.code_dirty),
                      package_versions=self.package_versions,
                      params_sha256=self.params_sha256)
        else:  # started by hand (a driver's stack): this node's code and scenario
            sc.update(provenance.report_fields(sc))
        return sc


def warm_up(core: Any) -> None:
    """Build one report, finalise two steps on a copy of ``core`` (``RunMonitor.warm_up``)
    and decode one default message of every recorded type the rosbags way."""
    core.snapshot()
    core.warm_up()
    for _, msgtype in bagio.recorded_topics():
        bagio.deserialize(serialize_message(_msg_class(msgtype)()), msgtype)


def _msg_class(msgtype: str):
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


class EnergyMonitor(IbevNode):
    """The energy monitor (see module docstring).

    Parameters
    ----------
    params : MonitorNodeParams, optional
        Instead of declaring ROS parameters (tests, composition).
    **node_kwargs
        Passed to ``rclpy.node.Node`` (``namespace``, ``parameter_overrides``, ...).
    """

    def __init__(self, params: Optional[MonitorNodeParams] = None, **node_kwargs):
        super().__init__("energy_monitor", MonitorNodeParams, params=params, **node_kwargs)
        p: MonitorNodeParams = self.params
        self.run_dir = Path(p.run_dir).resolve()
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"run_dir: {p.run_dir!r} cannot be created ({exc})") from None
        self.bag_path = self.run_dir / p.bag_name
        self.report_path = self.run_dir / p.report_name
        self.progress_path = self.run_dir / p.progress_name
        for target in (self.bag_path, self.report_path, self.progress_path):
            if target.parent != self.run_dir:  # belt and braces after _plain_name
                raise ValueError(f"{target} is outside run_dir {self.run_dir}")
        if self.bag_path.exists():
            raise ValueError(f"bag_name: {self.bag_path} exists already; a run directory "
                             "holds one run")
        origin = 0 if p.time_mode == "sim" else None
        window = p.window_steps or None
        scenario = p.scenario()
        vehicle = str(Path(p.vehicle_path).resolve()) if p.vehicle_path else None
        namespace = self.get_namespace()
        input_nodes = tuple(bagio.resolve(namespace, n) for n in p.input_node_names())
        self.core = RunMonitor(MonitorConfig(rate_hz=p.rate_hz, origin_ns=origin,
                                             window_steps=window, scenario=scenario,
                                             trace_points=0,  # plots come from the bag
                                             vehicle=vehicle, input_nodes=input_nodes))
        self.throttle = BurstThrottle(p.warn_quiet_s)
        #: the loop topics' decoder from the bytes, the monitor's (lenient) rules (None:
        #: every message the reference way)
        self.fast: Optional[WireDecoder] = WireDecoder(strict=False) if p.fast_decode else None
        meta = dict(scenario, rate_hz=float(p.rate_hz), time_mode=p.time_mode,
                    origin_ns=origin, window_steps=window, namespace=namespace,
                    node=self.get_fully_qualified_name(), vehicle_path=vehicle,
                    input_nodes=list(input_nodes))
        topics = [(self.resolve_topic_name(n), t) for n, t in bagio.recorded_topics()]
        self.recorder = bagio.BagRecorder(
            self.bag_path, topics, meta,
            run_meta_topic=self.resolve_topic_name(bagio.RUN_META_TOPIC))
        self.report: Optional[Dict[str, Any]] = None
        self._closed = False
        self._rejections = 0
        self.pub_indices = self.pub(DiagnosticArray, contract.ENERGY_INDICES)
        self._indices_topic = self.resolve_topic_name(contract.ENERGY_INDICES)
        # flow control (sim): the newest plant/energy stamp taken and the last one acked;
        # energy/ack is offered once the awaited publishers are matched (below)
        self.pub_ack = None
        awaited = [t.strip() for t in p.await_publishers.split(",") if t.strip()]
        recorded = [n for n, _ in bagio.recorded_topics()]
        bad = [t for t in awaited if t not in recorded]
        if bad:
            raise ValueError(f"await_publishers: {', '.join(bad)}: not a recorded topic; "
                             f"accepted: {', '.join(recorded)}")
        self.acks_sent = 0
        self._ack_ns = -1
        self._acked_ns = -1
        self._ack_period_ns = int(p.ack_period_steps) * contract.dt_ns_from_rate(p.rate_hz)
        self.depth = p.history_depth()
        deep = qos_profile(contract.QosSpec(depth=self.depth))
        self.subs = []
        # realtime: the start protocol; every other topic waits behind the gate for t_0
        gate = self.open_start_gate(START_TIMEOUT_S) if p.time_mode == "realtime" else None
        for name, msgtype in bagio.recorded_topics():
            if name == contract.ENERGY_INDICES:
                continue
            qos = deep if contract.topic(name).in_loop else topic_qos(name)
            callback = self._make_callback(name, self.resolve_topic_name(name), msgtype)
            if gate is not None:
                callback = (self._releasing(callback) if name == contract.PLANT_START
                            else gate.wrap(callback))
            self.subs.append(self.create_subscription(_msg_class(msgtype), name,
                                                      self.guard(callback), qos, raw=True))
        if p.time_mode == "sim" and awaited:
            by_name = {sub.topic_name: sub for sub in self.subs}
            checks = [(f"a publisher of {t}",
                       lambda sub=by_name[self.resolve_topic_name(t)]:
                       sub.get_publisher_count() >= 1) for t in awaited]
            # a sample sent before this reader has matched its writer is never delivered
            # (volatile): the plant starts only once energy/ack is offered, after the match
            self.when_ready(checks, self._offer_ack, START_TIMEOUT_S)
        elif p.time_mode == "sim":
            self._offer_ack()
        # the first report imports the report's key order and its metrics (0.4-1.5 s), the
        # first finalised step loads its kernels, the first message of a type the fast
        # decoder declines builds its rosbags decoder (13 ms for reference/end): now, not in
        # a callback, which in a composed realtime run would stall the loop
        self.warm_up("report", lambda: warm_up(self.core))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(p.publish_period_s, self.guard(self._publish_indices), clock=steady)
        self.create_timer(p.flush_period_s, self.guard(self.recorder.flush), clock=steady)
        master = {self.resolve_topic_name(n) for n, _ in bagio.recorded_topics()
                  if n == contract.CLOCK or n.startswith("plant/")}
        self._master_subs = [sub for sub in self.subs if sub.topic_name in master]
        self._master_seen = False
        self._ending_since_s: Optional[float] = None  # the end is here, stragglers awaited
        self._taken = 0  # messages taken (any topic, accepted or not)
        self._taken_when_gone: Optional[int] = None
        self.create_timer(TIME_MASTER_CHECK_S, self.guard(self._check_time_master),
                          clock=steady)
        self.get_logger().info(f"recording {len(self.subs)} topics into {self.bag_path} "
                               f"(history depth {self.depth})")

    def _offer_ack(self) -> None:
        if self.pub_ack is None:
            self.pub_ack = self.pub(Header, contract.ENERGY_ACK)

    # ------------------------------------------------------------------ input
    def _releasing(self, callback):
        """``plant/start``'s callback: record and feed it, then open the gate once the
        core has its origin."""
        def on_start(raw: bytes) -> None:
            callback(raw)
            if self.core.origin_ns is not None:
                self.release_start(self.core.origin_ns)
        return on_start

    def _make_callback(self, name: str, resolved: str, msgtype: str):
        core, rec, fast = self.core, self.recorder, self.fast
        check_end = name in (contract.COMMAND, contract.PLANT_ENERGY, contract.PROFILE_END,
                             contract.INPUT_COUNTS)
        ack = name == contract.PLANT_ENERGY and self.params.time_mode == "sim"

        def on_raw(raw: bytes) -> None:
            if self._closed:
                return
            self._taken += 1
            t_ns = rec.write(resolved, raw)
            rej, stamp_ns = core.feed_raw(name, raw, msgtype, fast, log_time_ns=t_ns)
            if rej is not None:
                self._warn(name, rej)
            elif ack:
                self._ack(stamp_ns)
            if (check_end or self._ending_since_s is not None) and core.is_finished():
                self._end_of_run()

        return on_raw

    def _check_time_master(self) -> None:
        """Stop by itself once the plant's (or driver's) writers are all gone.

        Everything the plant published and flushed is in this node's reader histories by
        then, and its callbacks are queued ahead of this timer: the stop waits for one more
        period in which nothing new was taken, so that they have all run.
        """
        if self._closed:
            return
        writers = sum(sub.get_publisher_count() for sub in self._master_subs)
        if writers:
            self._master_seen, self._taken_when_gone = True, None
            return
        if not self._master_seen:
            return  # not started yet
        if self._taken_when_gone != self._taken:
            self._taken_when_gone = self._taken  # something arrived since: one more period
            return
        if self.core.is_finished():
            self._complete()  # the end came; nothing more will
            return
        self.stop("time master gone")
        self.finish()

    def _end_of_run(self) -> None:
        """The run reached its end: complete once every topic has its last step and every
        awaited node its input counters, or after :data:`END_GRACE_S` (then what is missing
        is counted)."""
        if self._closed:
            return
        now_s = time.monotonic()
        everything = self.core.all_at_end() and self.core.inputs_in()
        if self._ending_since_s is None:
            self._ending_since_s = now_s
            if not everything:
                self.create_timer(0.05, self.guard(self._end_of_run),
                                  clock=Clock(clock_type=ClockType.STEADY_TIME))
                return
        if everything or now_s - self._ending_since_s > END_GRACE_S:
            self._complete()

    def _ack(self, stamp_ns: int) -> None:
        """``plant/energy`` stamped ``stamp_ns`` was accepted: ack every ``ack_period_steps``."""
        if stamp_ns <= self._ack_ns:
            return
        self._ack_ns = stamp_ns
        if stamp_ns - self._acked_ns >= self._ack_period_ns:
            self.send_ack()

    def send_ack(self) -> None:
        """Publish ``energy/ack`` with the newest accepted ``plant/energy`` stamp."""
        if self.pub_ack is None or self._ack_ns < 0 or self._ack_ns == self._acked_ns:
            return
        self.pub_ack.publish(convert.header(self._ack_ns))
        self._acked_ns = self._ack_ns
        self.acks_sent += 1

    def _warn(self, name: str, rej) -> None:
        self._rejections += 1
        now_s = Clock(clock_type=ClockType.STEADY_TIME).now().nanoseconds * 1e-9
        before = self.throttle.suppressed
        if self.throttle.hit(now_s):
            extra = f" (previous burst: {before} more not logged)" if before else ""
            self.get_logger().warning(
                f"rejected {name}: {rej}; counted in report.json 'rejected'; further "
                f"rejections of this burst are counted, not logged{extra}")

    # ------------------------------------------------------------------ output
    def _stamp_ns(self) -> int:
        k = max(self.core.last_step, 0)
        origin = self.core.origin_ns or 0
        return origin + k * self.core.dt_ns

    def _publish_indices(self, rep: Optional[Dict[str, Any]] = None) -> None:
        if self._closed:
            return
        rep = self.core.snapshot() if rep is None else rep
        # every loop message received so far, accepted or not (finalised steps lag behind)
        rep = dict(rep, messages_total=int(sum(self.core.accepted.values())
                                           + rep["rejected_total"]))
        values = {}
        for k in INDEX_KEYS:
            v = rep.get(k)
            values[k] = v if isinstance(v, (int, float, str, bool)) else str(v)
        state = "running"
        if rep.get("complete"):
            state = "complete" if rep.get("lossless", True) else "complete, steps missing"
        msg = convert.indices_to_msg(self._stamp_ns(), values, message=state)
        self.pub_indices.publish(msg)
        self.recorder.write(self._indices_topic, serialize_message(msg))
        write_json_atomic(self.progress_path, progress_fields(rep, self.core.dt_ns * 1e-9,
                                                              state), indent=None)

    def _write_report(self, complete: bool, stopped: Optional[str] = None) -> Dict[str, Any]:
        rep = self.core.report(complete=complete)  # lossless/loss: monitor_core
        if stopped:
            rep["stopped"] = stopped
        write_json_atomic(self.report_path, rep)
        self.report = rep
        return rep

    def _complete(self) -> None:
        rep = self._write_report(True)
        self._publish_indices(rep)
        self._close_bag()
        self.get_logger().info(
            f"run complete: {rep['steps']} steps, E4 {rep['E4_Wh']:.6g} Wh, "
            f"missing {rep['missing_steps']}, duplicates {rep['duplicate_steps']}, "
            f"rejected {rep['rejected_total']}; wrote {self.report_path}")
        if "loss" in rep:
            self.get_logger().warning(f"the run reached its end but is not lossless: "
                                      f"{rep['loss']} (report.json: lossless false)")
        self.finish()

    def _close_bag(self) -> None:
        if not self._closed:
            self._closed = True
            self.recorder.close()

    def stop(self, reason: str = "signal") -> None:
        """Write the incomplete report and close the bag (idempotent; no-op when complete)."""
        if self._closed:
            return
        try:
            rep = self._write_report(False, stopped=reason)
            try:
                self._publish_indices(rep)  # the context may be shut down already
            except Exception:  # noqa: BLE001
                pass
            self.get_logger().warning(
                f"stopped ({reason}) before the end: last_step {rep['last_step']}, "
                f"{rep['steps']} steps; wrote {self.report_path} (complete: false)")
        finally:
            self._close_bag()

    def destroy_node(self):
        """SIGINT/SIGTERM and failures end here (``run_nodes`` destroys every node)."""
        self.stop("failure" if self.failure else "signal")
        return super().destroy_node()


def main(args=None) -> None:
    """Console script ``energy_monitor``: exit 0 on completion or SIGINT/SIGTERM (report
    written either way), 1 if the node failed, 2 for a parameter error (``run_nodes``)."""
    sys.exit(run_nodes([EnergyMonitor], args=sys.argv if args is None else args,
                       process=True, exit_process=True))
