"""``ibev-check-driver``: the command of the driver contract checker.

The checks are the pure core :mod:`ibev_energy.monitor.driver_check` (a bag is read there too); the
live listener is the thin node :mod:`ibev_energy.monitor.driver_check_node`, imported only for
``--listen``. This module only parses the command line and prints.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

from ibev_energy.monitor.driver_check import (TIME_MODES, CheckConfig, check_bag, exit_status,
                                              format_table)
from ibev_msgs_py import contract, jsonio


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ibev-check-driver",
        description="Check a vehicle driver against the ibev topic contract, topic by topic "
                    "(type, rate, stamps on the grid, finite and plausible values, battery "
                    "current sign, QoS), live or from a bag. Exit 0 all ok, 1 a check failed, "
                    "2 bad usage, 130 interrupted.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--listen", type=float, metavar="S", default=None,
                     help="listen to the live driver for S seconds (default 5) on the current "
                          "ROS_DOMAIN_ID")
    src.add_argument("--bag", type=Path, metavar="DIR", help="check a recorded bag instead")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="control rate of the driver (live default 100; a bag: its metadata, "
                        "else inferred from the stamps)")
    p.add_argument("--namespace", default=None,
                   help="namespace of the vehicle, e.g. /car1 (live default /; a bag: its "
                        "metadata)")
    p.add_argument("--time-mode", choices=TIME_MODES, default=None,
                   help="realtime: a vehicle driver (live default); sim: a simulated plant "
                        "in lock-step (sim-only topics allowed, receive times not checked)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Console entry point ``ibev-check-driver``."""
    p = build_parser()
    args = p.parse_args(argv)
    try:
        if args.rate_hz is not None:
            contract.dt_ns_from_rate(args.rate_hz)
        if args.listen is not None and not (0.0 < args.listen <= 3600.0):
            raise ValueError(f"--listen: {args.listen!r} s, accepted (0, 3600]")
    except ValueError as exc:
        p.error(str(exc))  # exit 2
    if args.bag is not None:
        if not args.bag.exists():
            p.error(f"--bag: {args.bag} does not exist")
        try:
            rep = check_bag(args.bag, args.rate_hz, args.time_mode, args.namespace)
        except (FileNotFoundError, ValueError, KeyError) as exc:
            print(f"ibev-check-driver: {exc}", file=sys.stderr)
            return 2
    else:
        cfg = CheckConfig(rate_hz=args.rate_hz or 100.0,
                          time_mode=args.time_mode or "realtime", source="listen")
        lst = None
        try:
            from ibev_energy.monitor.driver_check_node import Listener

            lst = Listener(cfg, namespace=args.namespace or "/")
            rep = lst.run(5.0 if args.listen is None else args.listen)
            _print(rep, args.json)
        except KeyboardInterrupt:  # before or after the listen itself
            print("ibev-check-driver: interrupted", file=sys.stderr)
            return 130
        finally:
            if lst is not None:
                lst.close()
        return exit_status(rep)
    _print(rep, args.json)
    return exit_status(rep)


def _print(rep: Mapping[str, Any], as_json: bool) -> None:
    print(jsonio.dumps(rep) if as_json else format_table(rep), flush=True)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
