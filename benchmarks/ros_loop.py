"""ROS loop benchmark: bare 3-node ring bounds vs. the WLTC 3b run of run_cycle.sh.

In one run:

1. the bare round trip of a 3-node ring (A -> B -> C -> A, one ``JointState`` of 16
   doubles per hop, reliable, depth 100), once as 3 processes and once as 3 nodes in one
   process on ``rclpy.experimental.EventsExecutor``. The *bare bound* of a mode is the time
   the ring needs for the same number of steps as the cycle (median round trip x steps);
2. the wall time of ``scripts/run_cycle.sh --cycle wltc3b --rate-hz 100`` in both modes
   (the nodes' time, from start of the first node to the end of the last, as the script
   reports it in run.log: "nodes done in X s");
3. the contract floor (``benchmarks/ros_floor.py``): the contract's own lock-step traffic
   per step (10 publications, 16 deliveries: clock, five plant samples, reference, estimate,
   command, energy, the monitor taking all of them raw) between five bare stand-in nodes,
   in both modes, as seconds for the same number of steps;
4. the ratios run time / bare bound (targets: each within 1.5), run time / contract floor,
   and contract floor / bare bound (what no implementation of this contract can beat).

Ring and floor are measured three times (before, between and after the two long runs;
this machine's speed drifts) and the median of the three is the bound.

The last line printed is one JSON object with ring_processes_s, ring_composed_s,
wltc_processes_s, wltc_composed_s, ratio_processes, ratio_composed, floor_processes_s,
floor_composed_s, ratio_floor_processes, ratio_floor_composed (and the details).

Usage::

    .venv/bin/python benchmarks/ros_loop.py [--trips 3000] [--cycle wltc3b] [--skip-runs]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
sys.path.insert(0, str(Path(__file__).resolve().parent))
import ros_floor  # noqa: E402  (benchmarks/ is not a package)


#: A ring node that hears nothing for this long after its first token fails (s): the
#: ring is broken (a neighbour ended early), and the benchmark reports it.
RING_STALL_S = 60.0
#: Token value that ends the ring: each node forwards it once and finishes.
STOP_TOKEN = -1.0


def _ring_node(index: int, trips: int, domain_in_process: bool = False):
    """Build ring node ``index`` (0 starts and times the trips).

    Node 0 numbers its tokens (``position[0]``) and takes only the reply to the token it
    sent last, so a warm-up re-send cannot put a second token in the timing: a stale copy
    that comes back is dropped. After ``trips`` timed trips it sends the stop token; nodes 1
    and 2 forward it and finish. A node whose upstream publisher has gone, or that hears
    nothing for RING_STALL_S, ends too (failing): no node waits for a ring that is broken.
    """
    from sensor_msgs.msg import JointState

    from ibev_msgs_py.ros import IbevNode, matched_pubs, matched_subs

    class RingNode(IbevNode):
        def __init__(self, **kw):
            super().__init__(f"ring{index}", **kw)
            self.out = self.pub(JointState, f"ring/hop{(index + 1) % 3}")
            self.inp = self.sub(JointState, f"ring/hop{index}", self._on)
            self.rtts = []
            self.t_sent = 0.0
            self.msg = JointState(name=[f"j{i}" for i in range(16)])
            self.msg.position = [float(i) for i in range(16)]
            self.seq = 0  # node 0: the token in flight
            self.heard = False
            self.t_heard = time.monotonic()
            self._retry = None
            if index == 0:
                self.when_ready([("out", matched_subs(self.out, 1)),
                                 ("in", matched_pubs(self.inp, 1))], self._warm, 60.0)
            self.create_timer(0.5, self.guard(self._check_ring))

        def _send(self, token: float, msg=None):
            msg = self.msg if msg is None else msg
            msg.position[0] = token
            self.t_sent = time.perf_counter()
            self.out.publish(msg)

        def _warm(self):
            # the other two may still be matching their hops: re-send until one returns
            self._send(0.0)
            self._retry = self.create_timer(0.5, lambda: self._send(float(self.seq)))

        def _check_ring(self):
            if self.done.done():
                return
            quiet_s = time.monotonic() - self.t_heard
            if self.heard and self.inp.get_publisher_count() == 0:
                self.fail(f"ring{index}: the upstream node ended before the stop token")
            elif self.heard and quiet_s > RING_STALL_S:
                self.fail(f"ring{index}: nothing heard for {quiet_s:.0f} s")

        def _on(self, msg):
            self.heard, self.t_heard = True, time.monotonic()
            token = msg.position[0]
            if index != 0:
                self.out.publish(msg)
                if token == STOP_TOKEN:
                    self.finish()
                return
            now = time.perf_counter()
            if token == STOP_TOKEN:
                self.finish()
                return
            if token != self.seq:
                return  # a stale copy of a re-sent token
            if self.seq == 0:
                self.destroy_timer(self._retry)  # the ring is closed: time from here on
            else:
                self.rtts.append(now - self.t_sent)
            self.seq += 1
            if self.seq > trips:
                self._send(STOP_TOKEN)
                self._retry = self.create_timer(0.5, lambda: self._send(STOP_TOKEN))
                return
            self._send(float(self.seq), msg)

    return RingNode


def ring_in_process(trips: int, domain_id: int, timeout_s: float = 900.0) -> list:
    import rclpy
    from ibev_msgs_py.ros import make_executor, spin_nodes
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    try:
        nodes = [_ring_node(i, trips)(context=ctx) for i in range(3)]
        ex = make_executor("events", context=ctx)
        for n in nodes:
            ex.add_node(n)
        if not spin_nodes(nodes[:1], ex, timeout_s=timeout_s):
            raise RuntimeError(f"ring (composed) did not finish in {timeout_s:g} s")
        rtts = list(nodes[0].rtts)
        ex.shutdown()
        for n in nodes:
            n.destroy_node()
        return rtts
    finally:
        rclpy.try_shutdown(context=ctx)


def ring_processes(trips: int, domain_id: int, timeout_s: float = 900.0,
                   executor: str = "events") -> list:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), IBEV_EXECUTOR=executor,
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rtts.json"
        ros_floor.run_children([[PY, __file__, "--ring-child", str(i), "--trips", str(trips),
                                 "--rtt-out", str(out)] for i in (1, 2, 0)], env, timeout_s,
                                result=out)
        return json.loads(out.read_text())


def _ring_child(index: int, trips: int, rtt_out: str) -> int:
    rc, node = ros_floor.run_one_node(_ring_node(index, trips))
    if index == 0 and node is not None:
        Path(rtt_out).write_text(json.dumps(node.rtts))
    elif index == 0:
        print(f"ring node 0: no node was built (run_nodes status {rc}); no round trips",
              file=sys.stderr, flush=True)
    return rc


def run_measured(cmd, env=None, timeout_s: float = 3600.0):
    """Run ``cmd``; return (returncode, stderr text, peak RSS in MiB of its largest process).

    ``os.wait4`` gives the rusage of that one child including the descendants it waited for
    (run_cycle.sh waits for every node), so each run's figure is its own, not cumulative.
    The child stays in this process's group and gets SIGTERM if this process dies; past
    ``timeout_s`` it gets SIGTERM (run_cycle.sh then stops its nodes), SIGKILL 30 s later.
    """
    from ibev_msgs_py import procs
    with tempfile.TemporaryDirectory(prefix="ibev-bench-run-") as logs:
        child = procs.Child(cmd, env=env, log_dir=logs, name="run", own_group=False)

        def stop():
            for sig, wait_s in ((signal.SIGTERM, 30.0), (signal.SIGKILL, 0.0)):
                try:
                    os.kill(child.pid, sig)
                except ProcessLookupError:
                    return
                if done.wait(wait_s):
                    return

        done = threading.Event()
        timer = threading.Timer(timeout_s, stop)
        timer.start()
        try:
            _, status, usage = os.wait4(child.pid, 0)
        finally:
            done.set()
            timer.cancel()
        child.proc.returncode = os.waitstatus_to_exitcode(status)
        return child.proc.returncode, child.stderr, usage.ru_maxrss / 1024.0


def run_cycle(mode: str, cycle: str, rate_hz: float, out: Path):
    """Wall time of the nodes (run.log) and peak RSS (MiB) of one run_cycle.sh run."""
    cmd = ["bash", str(ROOT / "scripts/run_cycle.sh"), "--cycle", cycle, "--mode", mode,
           "--rate-hz", str(rate_hz), "--out", str(out)]
    t0 = time.perf_counter()
    rc, stderr, rss_mb = run_measured(cmd)
    total = time.perf_counter() - t0
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({rc}):\n{stderr[-2000:]}")
    m = re.search(r"nodes done in ([0-9.]+) s", (out / "run.log").read_text())
    return (float(m.group(1)) if m else total), rss_mb


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trips", type=int, default=3000, help="ring round trips measured")
    ap.add_argument("--floor-steps", type=int, default=3000,
                    help="timed steps of the contract floor")
    ap.add_argument("--cycle", default="wltc3b")
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--skip-runs", action="store_true",
                    help="only the bounds (three rounds back to back)")
    ap.add_argument("--timeout-s", type=float, default=900.0,
                    help="fail (stopping every child) when one bound measurement takes longer")
    ap.add_argument("--ring-child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--rtt-out", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.ring_child is not None:
        return _ring_child(a.ring_child, a.trips, a.rtt_out)

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from ibev_msgs_py import contract
    from ibev_profiles.cycles import load_cycle
    from ibev_profiles.reference import Reference
    dt_ns = contract.dt_ns_from_rate(a.rate_hz)
    n_steps = Reference(load_cycle(a.cycle), dt_ns * 1e-9).n_steps
    n_flat = Reference(load_cycle("flat"), dt_ns * 1e-9).n_steps
    domain = int(os.environ.get("ROS_DOMAIN_ID", "168"))

    result = {"steps": n_steps, "cycle": a.cycle, "rate_hz": a.rate_hz,
              "trips_measured": a.trips, "floor_steps_measured": a.floor_steps}
    # This machine's speed drifts by up to 2x within minutes (measured: the same 3-process
    # ring 0.29 .. 0.75 ms): the bounds are measured three times, before, between and after
    # the two long runs, and the median of the three is the bound each run is divided by.
    rounds = []

    def measure_bounds(label: str) -> None:
        t = a.timeout_s
        r = {"ring_composed": statistics.median(ring_in_process(a.trips, domain, t)),
             "ring_processes": statistics.median(ring_processes(a.trips, domain, t)),
             "floor_composed": ros_floor.floor_composed(a.floor_steps, domain, t),
             "floor_processes": ros_floor.floor_processes(a.floor_steps, domain, t)}
        rounds.append(r)
        print(f"bounds ({label}), ms per step: bare ring composed {r['ring_composed'] * 1e3:.3f}, "
              f"processes {r['ring_processes'] * 1e3:.3f}; contract floor composed "
              f"{r['floor_composed'] * 1e3:.3f}, processes {r['floor_processes'] * 1e3:.3f}",
              flush=True)

    def bound_s(kind: str, mode: str) -> float:
        return statistics.median(r[f"{kind}_{mode}"] for r in rounds) * n_steps

    runs = {}
    with tempfile.TemporaryDirectory(prefix="ibev-bench-") as tmp:
        measure_bounds("before")
        for mode in ("composed", "processes"):
            if a.skip_runs:
                measure_bounds("again")
                continue
            # the short flat run first: the peak RSS of a 1500-step and of the long run
            # side by side shows whether memory grows with the length of a run
            _, rss_flat = run_cycle(mode, "flat", a.rate_hz, Path(tmp) / f"{mode}-flat")
            runs[mode] = run_cycle(mode, a.cycle, a.rate_hz, Path(tmp) / mode) + (rss_flat,)
            print(f"{a.cycle} via run_cycle.sh --mode {mode}: {runs[mode][0]:.1f} s", flush=True)
            measure_bounds("between" if mode == "composed" else "after")
    for key in rounds[0]:
        result[f"{key}_step_ms_rounds"] = [r[key] * 1e3 for r in rounds]
    for mode in ("composed", "processes"):
        ring, floor = bound_s("ring", mode), bound_s("floor", mode)
        result[f"ring_{mode}_s"], result[f"floor_{mode}_s"] = ring, floor
        result[f"ring_rtt_{mode}_ms"] = ring / n_steps * 1e3
        result[f"floor_over_ring_{mode}"] = floor / ring
        print(f"{mode}: bare ring bound {ring:.1f} s, contract floor {floor:.1f} s for {n_steps} "
              f"steps (floor = {floor / ring:.2f} x the bare bound)", flush=True)
        if mode in runs:
            wall, rss, rss_flat = runs[mode]
            result[f"wltc_{mode}_s"] = wall
            result[f"ratio_{mode}"] = wall / ring
            result[f"ratio_floor_{mode}"] = wall / floor
            result[f"peak_rss_{mode}_flat_mb"] = rss_flat
            result[f"peak_rss_{mode}_{a.cycle}_mb"] = rss
            print(f"  {a.cycle} via run_cycle.sh --mode {mode}: {wall:.1f} s = "
                  f"{wall / ring:.2f} x its bare bound (target 1.5), {wall / floor:.2f} x the "
                  f"contract floor; peak RSS of its largest process {rss:.0f} MiB (flat, "
                  f"{n_flat} steps: {rss_flat:.0f} MiB)", flush=True)
    result["peak_rss_benchmark_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"peak RSS of this script: {result['peak_rss_benchmark_mb']:.0f} MiB", flush=True)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
