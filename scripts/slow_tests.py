"""Write ``tests/slow_tests.txt`` from a pytest log with ``--durations=0``.

Usage::

    IBEV_SLOW_LIST=off scripts/test.sh --quick -q --durations=0 > durations.log
    .venv/bin/python scripts/slow_tests.py durations.log [--threshold-s 1.0] > tests/slow_tests.txt

A test whose call and setup take at least the threshold is listed by its node id; a module
whose setup phase (a module fixture) takes that long is listed as a whole (its fixture is
paid by whichever of its tests runs first). The root ``conftest.py`` marks the listed tests
``slow``, so ``scripts/test.sh --quick`` (``-m "not slow"``) leaves them out; the full suite
runs them all the same. ``IBEV_SLOW_LIST=off`` measures the listed tests too; the tests
marked slow in their code are not in the log and stay marked.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import defaultdict

LINE = re.compile(r"^\s*([0-9.]+)s (call|setup|teardown)\s+(\S+)\s*$")


def slow_ids(text: str, threshold_s: float):
    per_test = defaultdict(float)
    modules = set()
    for line in text.splitlines():
        m = LINE.match(line)
        if not m:
            continue
        seconds, phase, nodeid = float(m.group(1)), m.group(2), m.group(3)
        per_test[nodeid] += seconds
        if phase == "setup" and seconds >= threshold_s:
            modules.add(nodeid.split("::")[0])
    tests = {t for t, s in per_test.items()
             if s >= threshold_s and t.split("::")[0] not in modules}
    return sorted(modules), sorted(tests)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--threshold-s", type=float, default=1.0)
    a = ap.parse_args(argv)
    modules, tests = slow_ids(open(a.log).read(), a.threshold_s)
    if not modules and not tests:
        print(f"slow_tests.py: no durations in {a.log} (run pytest with --durations=0)",
              file=sys.stderr)
        return 1
    print(f"# tests marked slow by conftest.py: call + setup >= {a.threshold_s:g} s in a "
          "measured run (scripts/slow_tests.py)")
    for name in modules + tests:
        print(name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
