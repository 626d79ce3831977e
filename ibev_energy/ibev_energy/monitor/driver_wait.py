"""``python -m ibev_energy.monitor.driver_wait``: wait until a vehicle driver is on the ROS graph.

``scripts/run_cycle.sh --plant external`` starts every node but the plant and runs this
beside them: it exits 0 once every topic a driver publishes (:data:`DRIVER_TOPICS`) has a
publisher in the node's namespace, and 1 after ``--timeout-s`` (steady clock) naming the
topics still without one, so that a run without a driver ends with a message instead of
waiting for its overall timeout. Exit 2: bad usage.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import List, Optional, Sequence

from ibev_msgs_py import contract

#: What a driver publishes (the contract rows of "plant / vehicle driver").
DRIVER_TOPICS = tuple(t.name for t in contract.TOPICS if t.publisher == "plant / vehicle driver")


def missing(count_publishers, topics: Sequence[str] = DRIVER_TOPICS) -> List[str]:
    """The topics of ``topics`` whose publisher count (``count_publishers(name)``) is 0."""
    return [t for t in topics if count_publishers(t) < 1]


def wait_for(count_publishers, timeout_s: float, period_s: float = 0.1,
             now_s=time.monotonic, sleep=time.sleep) -> List[str]:
    """Poll until no driver topic lacks a publisher or ``timeout_s`` passed; returns what
    still lacks one (empty: the driver is there)."""
    t_end = now_s() + timeout_s
    while True:
        lacking = missing(count_publishers)
        if not lacking or now_s() >= t_end:
            return lacking
        sleep(period_s)


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    own = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    ap = argparse.ArgumentParser(prog="python -m ibev_energy.monitor.driver_wait",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--timeout-s", type=float, default=60.0,
                    help="give up after this many seconds (default 60)")
    a = ap.parse_args(own)
    if not a.timeout_s > 0:
        ap.error(f"--timeout-s: {a.timeout_s}, accepted a number of seconds > 0")
    import rclpy
    rclpy.init(args=["driver_wait"] + argv)
    node = rclpy.create_node("driver_wait")
    ns = node.get_namespace()
    try:
        lacking = wait_for(node.count_publishers, a.timeout_s)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if lacking:
        print(f"driver_wait: no vehicle driver after {a.timeout_s:g} s in namespace {ns}: "
              f"no publisher of {', '.join(lacking)}", file=sys.stderr)
        return 1
    print(f"driver_wait: driver found in namespace {ns} ({', '.join(DRIVER_TOPICS)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
