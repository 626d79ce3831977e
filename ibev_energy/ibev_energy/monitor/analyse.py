"""``ibev-analyse BAG [--json] [--plots DIR]``: the run report from a bag alone.

The bag is replayed, message by message in its log-time (= receive) order, through the
same :class:`ibev_energy.monitor.monitor_core.RunMonitor` the live ``energy_monitor`` uses, so the
report equals the ``report.json`` the monitor wrote (``wall_s`` included: both are the
receive-time span of the loop messages). Only the contract topics are needed, so a bag
recorded from a real vehicle works too; the scenario metadata (rate, origin, model ...)
comes from the bag's ``custom_data`` or its ``run_meta`` message; for a foreign bag the
origin is the first stamp and the rate is inferred from the median stamp step (or given
with ``--rate-hz``; ``--origin`` overrides the origin). Reading streams: memory is bounded by the
monitor's window and the plot decimation, not by the run length.

JSON: NaN is written as ``null`` (strict JSON).

:func:`mark_incomplete` / :func:`mark_main` add the supervisor's view of an incomplete run
(faults, interruption, how far it got) to ``report.json``; ``scripts/run_cycle.sh`` calls
them after a fault or an interrupt.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple

from ibev_energy.monitor import bag as bagio
from ibev_msgs_py import provenance
from ibev_energy.monitor.monitor_core import MonitorConfig, RunMonitor
from ibev_msgs_py import contract, convert, jsonio
from ibev_msgs_py.wire import WireDecoder

#: Scenario metadata keys stored in the bag and copied into the report.
SCENARIO_KEYS = ("model", "design_model", "plant", "cycle", "estimator", "controller",
                 "noise", "seed", "engine") + provenance.KEYS


def infer_rate_hz(path, samples: int = 64) -> Optional[float]:
    """Control rate of a foreign bag from the median stamp step of its first loop topic.

    Streams the start of the bag only (``samples`` stamps of one topic); None if no loop
    topic has two stamps.
    """
    import statistics

    stamps: Dict[str, list] = {}
    for topic, msgtype, _, raw in bagio.iter_messages(path):
        name = bagio.contract_name(topic)
        if name not in contract.TOPICS_BY_NAME or not contract.topic(name).in_loop:
            continue
        msg = bagio.deserialize(raw, msgtype)
        t = (convert.time_to_ns(msg.clock) if name == contract.CLOCK
             else convert.time_to_ns(msg.header.stamp))
        lst = stamps.setdefault(name, [])
        if not lst or t != lst[-1]:
            lst.append(t)
        if len(lst) > samples:
            break
    best = max(stamps.values(), key=len, default=[])
    if len(best) < 2:
        return None
    step = statistics.median(b - a for a, b in zip(best, best[1:]))
    return contract.NS_PER_S / step if step > 0 else None


def monitor_config_from_meta(meta: Dict[str, Any], rate_hz: Optional[float] = None,
                             origin: Optional[str] = None,
                             vehicle: Optional[str] = None) -> MonitorConfig:
    """:class:`MonitorConfig` from a bag's run metadata (overrides win when given).

    Without metadata (a bag recorded elsewhere, e.g. ``ros2 bag record`` on a vehicle) the
    origin is the first stamp (``auto``); the rate must then be given or inferred. The
    vehicle file (drive-quality road load) is ``vehicle``, else the monitor's
    ``vehicle_path`` recorded in the bag, else the plant model's default set.
    """
    rate = float(rate_hz if rate_hz is not None else meta.get("rate_hz", 100.0))
    if origin is None:
        origin_ns = meta["origin_ns"] if "origin_ns" in meta else None
    else:
        origin_ns = None if origin == "auto" else int(origin)
    window = meta.get("window_steps")
    return MonitorConfig(rate_hz=rate, origin_ns=origin_ns,
                         window_steps=int(window) if window else None,
                         scenario={k: meta[k] for k in SCENARIO_KEYS if k in meta},
                         vehicle=vehicle or meta.get("vehicle_path") or None,
                         input_nodes=tuple(meta.get("input_nodes") or ()))


def analyse_bag(path, rate_hz: Optional[float] = None, origin: Optional[str] = None,
                max_points: int = 20000,
                vehicle: Optional[str] = None) -> Tuple[Dict[str, Any], RunMonitor]:
    """Replay a bag through :class:`RunMonitor`.

    Parameters
    ----------
    path : path-like
        rosbag2 directory (closed, or left unclosed by a killed recorder).
    rate_hz, origin : optional
        Override the bag's metadata (``origin``: integer ns or ``"auto"``).
    max_points : int
        Rows kept for plots (decimated evenly).
    vehicle : str, optional
        Vehicle parameter file for the drive-quality figures (default: the bag's).

    Returns
    -------
    report : dict
        The report (the fields of ``report.json``); ``bag_reader`` and ``bag_truncated``
        say how the bag was read.
    monitor : RunMonitor
        The monitor after the replay (``monitor.trace.arrays()`` feeds the plots).
    """
    path = Path(path)
    meta = bagio.read_run_meta(path)
    inferred = None
    if rate_hz is None and "rate_hz" not in meta:
        inferred = infer_rate_hz(path)
        if inferred is None:
            raise ValueError(f"{path}: no run metadata and no loop topic to infer the rate "
                             "from; pass --rate-hz")
        # nominal rates are round numbers; 4 significant digits absorb a driver's jitter
        rate_hz = float(f"{inferred:.4g}")
    cfg = dataclasses.replace(monitor_config_from_meta(meta, rate_hz, origin, vehicle),
                              trace_points=int(max_points))
    mon = RunMonitor(cfg)
    # the live monitor's decoder; what it declines goes the reference way
    fast = WireDecoder(strict=False)
    ns = meta.get("namespace")
    status: Dict[str, Any] = {}
    for name, msgtype, t_ns, raw in bagio.iter_contract_messages(path, ns, with_status=status):
        if name in (bagio.RUN_META_TOPIC, contract.ENERGY_INDICES):
            continue
        mon.feed_raw(name, raw, msgtype, fast, log_time_ns=t_ns)
    rep = mon.report()
    if inferred is not None:
        rep["rate_inferred"] = True
    rep["bag_reader"] = status.get("reader")
    rep["bag_truncated"] = bool(status.get("truncated"))
    return rep, mon


def dumps(report: Dict[str, Any]) -> str:
    """The report as strict JSON (one object, keys in report order)."""
    return jsonio.dumps(report)


#: The topic whose last message says how far a node got: its own output. ``plant/energy``
#: is stamped t_{k+1} after the plant integrated step k.
NODE_OUTPUT_TOPICS = {"profile": contract.SPEED_REFERENCE, "plant": contract.PLANT_ENERGY,
                      "estimator": contract.ESTIMATE, "controller": contract.COMMAND}


def last_steps(path, names: Sequence[str]) -> Dict[str, Optional[int]]:
    """Last step of each contract topic in ``names`` recorded in a bag (closed or partial).

    Streams the bag and decodes only the last message of each wanted topic (receive order:
    one publisher per topic, reliable QoS, so the last received is the last published). The
    step is ``(stamp - origin_ns) / dt_ns`` rounded, minus one for ``plant/energy``; None for
    a topic without messages or a bag without a known origin.
    """
    path = Path(path)
    meta = bagio.read_run_meta(path)
    ns = meta.get("namespace")
    origin = meta.get("origin_ns")
    dt_ns = contract.dt_ns_from_rate(float(meta.get("rate_hz", 100.0)))
    last: Dict[str, Tuple[str, bytes]] = {}
    wanted = set(names)
    for topic, msgtype, _, raw in bagio.iter_messages(path):
        name = bagio.contract_name(topic, ns)
        if name in wanted:
            last[name] = (msgtype, raw)
    out: Dict[str, Optional[int]] = {n: None for n in names}
    for name, (msgtype, raw) in last.items():
        if origin is None:
            continue
        stamp = convert.time_to_ns(bagio.deserialize(raw, msgtype).header.stamp)
        k = int(round((stamp - int(origin)) / dt_ns))
        out[name] = k - 1 if name == contract.PLANT_ENERGY else k
    return out


def describe_exit(node: str, status: int) -> Dict[str, Any]:
    """A child's end as the shell saw it: ``status`` > 128 means killed by signal status-128.

    Returns ``exit_status``, ``signal`` (name or None) and ``detail`` (text).
    """
    sig = None
    if 128 < status < 160:
        try:
            sig = signal.Signals(status - 128).name
        except ValueError:
            sig = f"signal {status - 128}"
        detail = f"killed by {sig}"
    elif node == "plant" and status == 3:
        detail = "exit status 3: the watchdog applied the safe command (coast)"
    else:
        detail = f"exit status {status}"
    return {"exit_status": int(status), "signal": sig, "detail": detail}


def mark_incomplete(report: Optional[Dict[str, Any]], steps_planned: int,
                    faults: Sequence[Tuple[str, int, int]] = (),
                    interrupted: Optional[str] = None, timed_out_s: Optional[float] = None,
                    steps_reached: Optional[Dict[str, Optional[int]]] = None
                    ) -> Dict[str, Any]:
    """The report of an incomplete run, with the supervisor's findings.

    Parameters
    ----------
    report : dict or None
        The monitor's (or ``ibev-analyse``'s) report; None if there is none (a minimal one is
        made: ``last_step`` -1).
    steps_planned : int
        Steps of the whole cycle (``N_STEPS`` of ``composed plan``), > 0.
    faults : sequence of (node, pid, status)
        Children that failed on their own, in the order seen (status as the shell reports
        it: > 128 = killed by signal status - 128).
    interrupted : str, optional
        ``"SIGINT"`` or ``"SIGTERM"`` when the supervisor itself was stopped.
    timed_out_s : float, optional
        The run timeout that fired.
    steps_reached : dict, optional
        Last step per node output topic (:func:`last_steps`).

    Returns
    -------
    dict
        ``report`` with ``complete: false``, ``interrupted``, ``steps_planned``,
        ``last_step``, ``progress_frac`` = (last_step + 1) / steps_planned, ``faults`` (node,
        pid, exit_status, signal, detail, step_reached), ``incomplete_reason`` and, if the
        energy monitor failed, ``fault`` naming its exit.
    """
    if int(steps_planned) <= 0:
        raise ValueError(f"steps_planned: {steps_planned!r}; accepted: an integer > 0")
    rep = dict(report or {})
    last = rep.get("last_step")
    last = int(last) if isinstance(last, (int, float)) and math.isfinite(last) else -1
    reached = steps_reached or {}
    items = []
    for node, pid, status in faults:
        item = {"node": node, "pid": int(pid)}
        item.update(describe_exit(node, int(status)))
        topic = NODE_OUTPUT_TOPICS.get(node)
        item["step_reached"] = reached.get(topic) if topic else last
        items.append(item)
    reasons = []
    for item in items:
        at = item["step_reached"]
        where = f" after step {at}" if at is not None and at >= 0 else ""
        reasons.append(f"{item['node']} (pid {item['pid']}) {item['detail']}{where}")
    if timed_out_s is not None:
        reasons.append(f"run timeout after {timed_out_s:g} s (IBEV_RUN_TIMEOUT_S)")
    if interrupted:
        reasons.append(f"run_cycle.sh interrupted by {interrupted}")
    progress = min(max((last + 1) / int(steps_planned), 0.0), 1.0)
    rep.update(complete=False, interrupted=bool(interrupted), steps_planned=int(steps_planned),
               last_step=last, progress_frac=progress, faults=items,
               incomplete_reason=("; ".join(reasons) or "the run did not finish")
               + f" (reached step {last} of {int(steps_planned)})")
    if interrupted:
        rep["interrupt_signal"] = interrupted
    if timed_out_s is not None:
        rep["timeout_s"] = float(timed_out_s)
    monitor = [i for i in items if i["node"] == "energy_monitor"]
    if monitor:
        m = monitor[0]
        rep["fault"] = (f"energy_monitor (pid {m['pid']}) {m['detail']}; report written by "
                        f"ibev-analyse from the partial bag")
    return rep


def _parse_fault(text: str) -> Tuple[str, int, int]:
    node, sep, rest = text.partition(":")
    pid, sep2, status = rest.partition(":")
    try:
        if not (sep and sep2 and node):
            raise ValueError
        return node, int(pid), int(status)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fault {text!r}: accepted NODE:PID:STATUS, "
                                         "e.g. controller:1234:137") from None


def mark_main(argv: Optional[Sequence[str]] = None) -> int:
    """``RUN_DIR --steps-planned N [--fault NODE:PID:STATUS ...] [--interrupted SIG]
    [--timed-out S]``: rewrite ``RUN_DIR/report.json`` (atomically) as incomplete, with the
    faults (step reached from ``RUN_DIR/bag``); creates a minimal report if there is none."""
    p = argparse.ArgumentParser(prog="ibev-mark-incomplete", description=mark_main.__doc__)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--steps-planned", type=int, required=True)
    p.add_argument("--fault", type=_parse_fault, action="append", default=[])
    p.add_argument("--interrupted", choices=("SIGINT", "SIGTERM"), default=None)
    p.add_argument("--timed-out", type=float, default=None, metavar="S")
    a = p.parse_args(argv)
    path = a.run_dir / "report.json"
    report = None
    if path.exists():
        try:
            report = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            print(f"ibev-mark-incomplete: {path} unreadable ({exc}); writing a new one",
                  file=sys.stderr)
    bag = a.run_dir / "bag"
    reached: Dict[str, Optional[int]] = {}
    if bag.exists() and a.fault:
        try:
            reached = last_steps(bag, sorted(set(NODE_OUTPUT_TOPICS.values())))
        except (OSError, ValueError, KeyError) as exc:
            print(f"ibev-mark-incomplete: cannot read {bag} ({exc}); steps reached unknown",
                  file=sys.stderr)
    try:
        rep = mark_incomplete(report, a.steps_planned, a.fault, a.interrupted, a.timed_out,
                              reached)
    except ValueError as exc:
        print(f"ibev-mark-incomplete: {exc}", file=sys.stderr)
        return 2
    recovered = bagio.recovered_info(bag) if bag.exists() else None
    if recovered is not None:
        rep["bag_recovered"] = recovered
    jsonio.write_json_atomic(path, rep)
    print(f"ibev-mark-incomplete: {path}: complete false, {rep['incomplete_reason']}",
          file=sys.stderr)
    return 0


def _human(rep: Dict[str, Any]) -> str:
    lines = []
    for k, v in rep.items():
        if isinstance(v, dict):
            v = ", ".join(f"{a}={b}" for a, b in v.items()) or "-"
        elif isinstance(v, float):
            v = f"{v:.6g}"
        lines.append(f"{k:>20s}  {v}")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Console entry point ``ibev-analyse``."""
    p = argparse.ArgumentParser(prog="ibev-analyse", description=__doc__.split("\n")[0])
    p.add_argument("bag", help="rosbag2 directory (mcap storage)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--plots", metavar="DIR", help="write the Fig. 7 panels as PNG into DIR")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="control rate if the bag does not say (default: bag metadata or 100)")
    p.add_argument("--origin", default=None,
                   help="stamp of step 0 in ns, or 'auto' (= first stamp) for a foreign bag")
    p.add_argument("--max-points", type=int, default=20000, help="rows kept for the plots")
    p.add_argument("--vehicle", default=None, metavar="YAML",
                   help="vehicle parameter file for the drive-quality road load and rated "
                        "power (default: the one the monitor recorded, else the plant "
                        "model's default set)")
    args = p.parse_args(argv)
    path = Path(args.bag)
    if not path.exists():
        p.error(f"bag {path} does not exist")
    try:
        rep, mon = analyse_bag(path, args.rate_hz, args.origin, args.max_points, args.vehicle)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        print(f"ibev-analyse: {exc}", file=sys.stderr)
        return 1
    if args.plots:
        from ibev_energy.monitor.plots import plot_fig7

        title = " / ".join(str(rep.get(k)) for k in ("model", "cycle") if rep.get(k))
        files = plot_fig7(mon.trace.arrays(), args.plots, title=title or None)
        print(f"ibev-analyse: wrote {len(files)} plots to {args.plots}", file=sys.stderr)
    print(dumps(rep) if args.json else _human(rep))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
