"""Energy monitor per-message cost: the reference path vs. the fast path, without DDS.

The energy monitor's raw callback (``EnergyMonitor._make_callback.<locals>.on_raw``) does,
per message: write the bytes into the bag, decode them, feed the core, (plant/energy) ack,
(command, plant/energy, reference/end) check the end. This replays one run's messages
through both versions of that path in one process, side by side:

* ``old``: ``BagRecorder(direct=False)`` (rosbags ``Writer.write``), the rosbags typestore
  decoder (``bag.deserialize``) and ``RunMonitor.feed`` (``validate.decode`` inside), as
  the node did before its decoder from the bytes;
* ``new``: ``BagRecorder`` appending to the mcap chunk directly, ``wire.WireDecoder``
  (``strict=False``) and ``RunMonitor.feed_raw`` (declined messages the old way), as the
  node does now.

Both flush the bag's chunk every ``--flush-every`` messages (the node's 1 s flush timer:
about 1000 messages at 100 Hz) and use the source's log times, so both bags must hold
the same messages with the same log times and bytes, and both reports must be identical
(JSON, floats by repr): the script checks both and exits 1 otherwise.

Messages come from a recorded bag (``--bag RUN/bag``, e.g. from ``ROS_DOMAIN_ID=34
scripts/run_cycle.sh --cycle flat --mode composed --out /tmp/m_run``) or, by default, from
the synthetic run of :mod:`ibev_energy.monitor.monitor_synth` serialized with rclpy.

Printed: us/message of each path (best of ``--repeat``), the ratio old/new, a component
split (write / decode / feed, separate loops), the fast decoder's declines, peak RSS
(``resource.getrusage``) after loading and after each path; the last line is one JSON
object.

Usage::

    .venv/bin/python benchmarks/monitor_path.py [--bag DIR] [--steps 3000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import List, Tuple

from ibev_energy.monitor import bag as bagio
from ibev_energy.monitor.monitor_core import MonitorConfig, RunMonitor
from ibev_msgs_py import contract, convert
from ibev_msgs_py.validate import Rejected
from ibev_msgs_py.wire import WireDecoder

Msg = Tuple[str, str, str, bytes, int]  # contract name, bag topic, msgtype, raw, log time
CHECK_END = (contract.COMMAND, contract.PLANT_ENERGY, contract.PROFILE_END)


def rss_mib() -> float:
    """Peak resident set size of this process so far (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def load_bag(path: Path) -> Tuple[List[Msg], dict]:
    meta = bagio.read_run_meta(path)
    ns = meta.get("namespace")
    out: List[Msg] = []
    for topic, msgtype, t_ns, raw in bagio.iter_messages(path):
        name = bagio.contract_name(topic, ns)
        if name is None or name in (bagio.RUN_META_TOPIC, contract.ENERGY_INDICES):
            continue
        out.append((name, topic, msgtype, bytes(raw), int(t_ns)))
    return out, meta


def synthetic(steps: int) -> Tuple[List[Msg], dict]:
    from rclpy.serialization import serialize_message

    from ibev_energy.monitor.monitor_synth import SynthSpec, synthetic_run

    spec = SynthSpec(n_steps=steps)
    t0 = 1_800_000_000_000_000_000
    out = [(name, bagio.resolve("/", name), contract.topic(name).msg_type,
            serialize_message(msg), t0 + 1000 * i)
           for i, (name, msg) in enumerate(synthetic_run(spec))]
    return out, {"rate_hz": spec.rate_hz, "origin_ns": 0}


def _core(meta) -> RunMonitor:
    return RunMonitor(MonitorConfig(rate_hz=float(meta.get("rate_hz") or 100.0),
                                    origin_ns=meta.get("origin_ns", 0), trace_points=0))


def _recorder(path: Path, direct: bool) -> bagio.BagRecorder:
    topics = [(bagio.resolve("/", n), t) for n, t in bagio.recorded_topics()]
    return bagio.BagRecorder(path, topics, {"benchmark": "monitor_path"}, direct=direct)


#: Log times are replayed from here on (after the recorders' own wall-clock run_meta).
LOG_BASE_NS = 4_000_000_000_000_000_000


def _topics(msgs: List[Msg]) -> List[Msg]:
    # the recorder registers the resolved contract topics of the root namespace
    t0 = msgs[0][4] if msgs else 0
    return [(n, bagio.resolve("/", n), mt, raw, LOG_BASE_NS + t - t0)
            for n, _, mt, raw, t in msgs]


def run_old(msgs: List[Msg], meta, path: Path, flush_every: int):
    """The callback as it was: Writer.write, rosbags decode, feed (validate.decode)."""
    rec, core = _recorder(path, direct=False), _core(meta)
    acks = 0
    t0 = time.perf_counter()
    for i, (name, topic, msgtype, raw, log_ns) in enumerate(msgs):
        t_ns = rec.write(topic, raw, log_ns)
        msg = bagio.deserialize(raw, msgtype)
        rej = core.feed(name, msg, log_time_ns=t_ns)
        if rej is None and name == contract.PLANT_ENERGY:
            acks += convert.time_to_ns(msg.header.stamp) > 0
        if name in CHECK_END:
            core.is_finished()
        if i % flush_every == flush_every - 1:
            rec.flush()
    dt = time.perf_counter() - t0
    rec.close()
    return dt, core.report(), acks, {}


def run_new(msgs: List[Msg], meta, path: Path, flush_every: int):
    """The callback as it is: direct chunk append, WireDecoder, feed_raw."""
    rec, core, fast = _recorder(path, direct=True), _core(meta), WireDecoder(strict=False)
    acks = 0
    t0 = time.perf_counter()
    for i, (name, topic, msgtype, raw, log_ns) in enumerate(msgs):
        t_ns = rec.write(topic, raw, log_ns)
        rej, stamp_ns = core.feed_raw(name, raw, msgtype, fast, log_time_ns=t_ns)
        if rej is None and name == contract.PLANT_ENERGY:
            acks += stamp_ns > 0
        if name in CHECK_END:
            core.is_finished()
        if i % flush_every == flush_every - 1:
            rec.flush()
    dt = time.perf_counter() - t0
    rec.close()
    return dt, core.report(), acks, dict(fast.declined)


def components(msgs: List[Msg], meta, tmp: Path):
    """us/message of write, decode and feed alone, old and new (separate loops)."""
    n = len(msgs)
    out = {}
    for direct in (False, True):
        rec = _recorder(tmp / f"w{int(direct)}", direct)
        t0 = time.perf_counter()
        for _, topic, _, raw, log_ns in msgs:
            rec.write(topic, raw, log_ns)
        out["write_" + ("new" if direct else "old")] = (time.perf_counter() - t0) / n * 1e6
        rec.close()
    t0 = time.perf_counter()
    objs = [bagio.deserialize(raw, mt) for _, _, mt, raw, _ in msgs]
    out["deserialize_old"] = (time.perf_counter() - t0) / n * 1e6
    core = _core(meta)
    t0 = time.perf_counter()
    for (name, _, _, _, log_ns), o in zip(msgs, objs):
        core.feed(name, o, log_time_ns=log_ns)
    out["feed_old"] = (time.perf_counter() - t0) / n * 1e6
    ref = [o if name == contract.PROFILE_END else None for (name, *_), o in zip(msgs, objs)]
    del objs, core  # 15 objects per message alive would slow the collector below
    gc.collect()
    fast = WireDecoder(strict=False)

    def decode(name, raw):
        try:
            return fast.decode(name, raw)
        except Rejected:
            return None  # fed the reference way below: the same rejection

    t0 = time.perf_counter()
    dec = [decode(name, raw) for name, _, _, raw, _ in msgs]
    out["decode_new"] = (time.perf_counter() - t0) / n * 1e6
    core = _core(meta)
    t0 = time.perf_counter()
    for (name, _, mt, raw, log_ns), o, d in zip(msgs, ref, dec):
        if d is None:
            core.feed(name, o or bagio.deserialize(raw, mt), log_time_ns=log_ns)
        else:
            core.feed_decoded(name, d[0], d[1], log_time_ns=log_ns)
    out["feed_new"] = (time.perf_counter() - t0) / n * 1e6
    return {k: round(v, 3) for k, v in out.items()}


def same_bags(a: Path, b: Path) -> bool:
    """The same (topic, log time, bytes) sequence, the recorder's run_meta aside."""
    def rows(p):
        return [(t, ts, bytes(raw)) for t, _, ts, raw in bagio.iter_messages(p)
                if not t.endswith("/" + bagio.RUN_META_TOPIC)]
    return rows(a) == rows(b)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bag", type=Path, help="recorded run's bag (default: synthetic run)")
    ap.add_argument("--steps", type=int, default=3000, help="synthetic run steps")
    ap.add_argument("--repeat", type=int, default=5, help="runs per path (best is taken)")
    ap.add_argument("--flush-every", type=int, default=1000,
                    help="flush the bag chunk every this many messages (the node: 1 s)")
    a = ap.parse_args(argv)
    msgs, meta = load_bag(a.bag) if a.bag else synthetic(a.steps)
    msgs = _topics(msgs)
    gc.collect()
    gc.freeze()  # the replayed corpus is not the monitor's: keep it out of the collector
    source = str(a.bag) if a.bag else f"synthetic {a.steps} steps"
    rss = {"loaded": rss_mib()}
    best = {"old": float("inf"), "new": float("inf")}
    reports, acks, declined = {}, {}, {}
    ok = True
    with tempfile.TemporaryDirectory(prefix="monitor_path_") as tmp:
        tmp = Path(tmp)
        for r in range(a.repeat):
            for label, fn in (("old", run_old), ("new", run_new)):
                gc.collect()
                path = tmp / f"{label}{r}"
                dt, rep, n_ack, dec = fn(msgs, meta, path, a.flush_every)
                best[label] = min(best[label], dt)
                reports[label] = json.dumps(rep, sort_keys=True)
                acks[label], declined[label] = n_ack, dec
                rss[label] = rss_mib()
        ok &= reports["old"] == reports["new"] and acks["old"] == acks["new"]
        ok &= same_bags(tmp / "old0", tmp / "new0")
        comp = components(msgs, meta, tmp)
    n = len(msgs)
    us = {k: v / n * 1e6 for k, v in best.items()}
    ratio = us["old"] / us["new"]
    print(f"source: {source}: {n} messages ({n / max(1, json.loads(reports['new'])['steps']):.1f}"
          f" per step), best of {a.repeat}")
    print(f"old path: {us['old']:.2f} us/message")
    print(f"new path: {us['new']:.2f} us/message   ratio old/new: {ratio:.2f}")
    print("components (us/message): " + ", ".join(f"{k} {v}" for k, v in comp.items()))
    print(f"fast decoder declined: {declined['new'] or 'none'}")
    print("peak RSS (MiB): " + ", ".join(f"after {k} {v:.1f}" for k, v in rss.items()))
    print(f"reports identical: {reports['old'] == reports['new']}; bags: same messages, log "
          f"times and bytes: {ok}")
    print(json.dumps({"source": source, "messages": n, "old_us_per_msg": round(us["old"], 3),
                      "new_us_per_msg": round(us["new"], 3), "ratio": round(ratio, 3),
                      "components_us": comp, "declined": declined["new"],
                      "peak_rss_mib": {k: round(v, 1) for k, v in rss.items()},
                      "identical": bool(ok)}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
