"""Sense-to-actuate latency of a realtime loop, in constant memory (no rclpy).

The plant feeds :class:`LatencyRecorder` with steady-clock times (ns): when it publishes the
sample of step k (``sample_published``) and when it takes the command that answers it, the
command stamped with step k's stamp (``command_taken``). Memory does not grow with the
length of a run: quantiles come from log-spaced histograms (:class:`LogHistogram`), and the
publish times are kept for the last ``window_steps`` steps only.

Definitions (``dt`` the nominal period, ``t_pub(k)`` the publish time of sample k, ``t_0``
the steady-clock origin of the step grid: the ``origin_ns`` given, else ``t_pub(0)``):

latency of step k
    ``t_cmd(k) - t_pub(k)``, where ``t_cmd(k)`` is when the first command for step k was
    taken. A command for step k older than the window has no latency (``untimed``; it
    counts as missed).
missed
    Steps whose command was not taken by ``t_0 + (k + 1) * dt``, the time sample k+1 is due
    on the nominal grid, or never. Steps still in time when :meth:`LatencyRecorder.finish`
    is called (the run ended before their deadline) are ``pending``, not missed.
stale_steps
    Steps whose command was not in when sample k+1 was actually published (the plant
    integrated step k with an older command); differs from ``missed`` only when the plant
    publishes off the grid.
period jitter
    ``|t_pub(k) - t_pub(k-1) - dt|`` for consecutive steps (p99 and max): how irregular
    the sample period is.
publish lag
    ``t_pub(k) - (t_0 + k * dt)``: how late sample k went out against the grid (p99 of
    the lag clipped at 0, exact signed max). A lag that grows without bound means the plant
    loses periods (its timer skips ticks it was too late for).

Every quantile is the *upper edge* of the histogram bin that holds the nearest-rank order
statistic, capped at the exact maximum: never below the exact value, and at most one bin
above it (a factor ``10 ** (1 / bins_per_decade)``, 2.3 % at the default 100, plus 1 ns of
rounding; below the lowest edge, 1 us for latency, 0.1 us for jitter and lag, the bound is
that edge).
"""

from __future__ import annotations

import bisect
import json
import math
from typing import Any, Dict, Iterable, List, Optional

#: Prefix of the plant's one stdout line with its latency summary (realtime mode).
LATENCY_PREFIX = "IBEV_LATENCY "


class LogHistogram:
    """Counts of non-negative integers (ns) in log-spaced bins, with exact count and max.

    Bin 0 holds ``[0, lo_ns)``, then ``bins_per_decade`` bins per decade up to ``hi_ns``,
    and one overflow bin ``[hi_ns, inf)`` (its quantile is the exact maximum).

    Parameters
    ----------
    lo_ns, hi_ns : int
        Lowest and highest finite bin edge (ns); ``0 < lo_ns < hi_ns``.
    bins_per_decade : int
        Resolution: neighbouring edges differ by a factor ``10 ** (1 / bins_per_decade)``.
    """

    def __init__(self, lo_ns: int = 1_000, hi_ns: int = 100_000_000_000,
                 bins_per_decade: int = 100):
        if not 0 < int(lo_ns) < int(hi_ns):
            raise ValueError(f"lo_ns, hi_ns: ({lo_ns}, {hi_ns}); accepted 0 < lo_ns < hi_ns")
        if int(bins_per_decade) < 1:
            raise ValueError(f"bins_per_decade: {bins_per_decade}; accepted an integer >= 1")
        decades = math.log10(int(hi_ns) / int(lo_ns))
        n = int(math.ceil(decades * int(bins_per_decade) - 1e-9))
        edges = sorted({int(math.ceil(int(lo_ns) * 10.0 ** (j / int(bins_per_decade))))
                        for j in range(n)} | {int(lo_ns), int(hi_ns)})
        self.edges: List[int] = edges  # bin b holds [edges[b-1], edges[b])
        self.counts: List[int] = [0] * (len(edges) + 1)
        self.count = 0
        self.max_ns: Optional[int] = None

    def add(self, value_ns: int) -> None:
        """Count one value (ns, >= 0)."""
        v = int(value_ns)
        if v < 0:
            raise ValueError(f"value_ns: {value_ns}; accepted a value >= 0")
        self.counts[bisect.bisect_right(self.edges, v)] += 1
        self.count += 1
        if self.max_ns is None or v > self.max_ns:
            self.max_ns = v

    def quantile_ns(self, p: float) -> Optional[int]:
        """Upper bound of the nearest-rank ``p`` quantile (ns); None when empty.

        The upper edge of the bin of the ``ceil(p * count)``-th smallest value, capped at
        the exact maximum (``p = 1`` gives the maximum).
        """
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p: {p}; accepted 0 <= p <= 1")
        if self.count == 0:
            return None
        rank = max(1, math.ceil(p * self.count))
        seen = 0
        for b, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                edge = self.edges[b] if b < len(self.edges) else self.max_ns
                return min(edge, self.max_ns)
        return self.max_ns  # not reached: the counts add up to count


def _ms(value_ns: Optional[int]) -> Optional[float]:
    return None if value_ns is None else value_ns / 1e6


class LatencyRecorder:
    """Sense-to-actuate latency, missed periods and period jitter (see module docstring).

    Parameters
    ----------
    dt_ns : int
        Nominal period (ns), > 0.
    origin_ns : int, optional
        Steady-clock time of step 0 on the grid; default the publish time of sample 0.
    window_steps : int
        Publish times kept (the newest steps): a command for an older step is ``untimed``.
    bins_per_decade : int
        Resolution of the quantiles (:class:`LogHistogram`).
    """

    def __init__(self, dt_ns: int, origin_ns: Optional[int] = None, window_steps: int = 4096,
                 bins_per_decade: int = 100):
        if int(dt_ns) <= 0:
            raise ValueError(f"dt_ns: {dt_ns}; accepted an integer > 0")
        if int(window_steps) < 2:
            raise ValueError(f"window_steps: {window_steps}; accepted an integer >= 2")
        self.dt_ns = int(dt_ns)
        self.origin_ns: Optional[int] = None if origin_ns is None else int(origin_ns)
        self.window = int(window_steps)
        self._pub_k: List[int] = [-1] * self.window  # ring: step, publish time
        self._pub_t: List[int] = [0] * self.window
        self.latency = LogHistogram(bins_per_decade=bins_per_decade)
        self.jitter = LogHistogram(lo_ns=100, bins_per_decade=bins_per_decade)
        self.lag = LogHistogram(lo_ns=100, bins_per_decade=bins_per_decade)
        self.lag_max_ns: Optional[int] = None
        self.steps = 0  # samples published
        self.last_k = -1  # newest sample published
        self.answered_k = -1  # newest step a command was taken for
        self.timely = 0  # commands taken by their deadline
        self.untimed = 0  # commands for a step older than the window
        self.stale_steps = 0
        self.finished_ns: Optional[int] = None

    def _due_ns(self, k: int) -> int:
        return self.origin_ns + k * self.dt_ns

    def sample_published(self, k: int, t_ns: int) -> None:
        """Sample of step ``k`` published at ``t_ns``; steps strictly increase."""
        k, t = int(k), int(t_ns)
        if k <= self.last_k:
            raise ValueError(f"sample_published: step {k} after step {self.last_k}; accepted "
                             "a step after the newest published")
        if self.finished_ns is not None:
            return
        if self.origin_ns is None:
            self.origin_ns = t - k * self.dt_ns
        if self.last_k >= 0:
            if k == self.last_k + 1:
                prev_t = self._pub_t[self.last_k % self.window]
                self.jitter.add(abs(t - prev_t - self.dt_ns))
            if self.answered_k < self.last_k:
                self.stale_steps += 1  # step last_k was integrated without its answer
        lag = t - self._due_ns(k)
        self.lag.add(max(0, lag))
        self.lag_max_ns = lag if self.lag_max_ns is None else max(self.lag_max_ns, lag)
        self._pub_k[k % self.window] = k
        self._pub_t[k % self.window] = t
        self.last_k = k
        self.steps += 1

    def command_taken(self, k: int, t_ns: int) -> bool:
        """Command for step ``k`` taken at ``t_ns``; False when it is not the first for a new
        step (older than or equal to the newest answered: ignored)."""
        k, t = int(k), int(t_ns)
        if k > self.last_k:
            raise ValueError(f"command_taken: step {k} is ahead of the newest published "
                             f"sample (step {self.last_k}); accepted a published step")
        if k <= self.answered_k or k < 0 or self.finished_ns is not None:
            return False
        self.answered_k = k
        if self._pub_k[k % self.window] != k:
            self.untimed += 1  # its publish time has left the window
            return True
        self.latency.add(max(0, t - self._pub_t[k % self.window]))
        if t <= self._due_ns(k + 1):
            self.timely += 1
        return True

    def finish(self, t_ns: int) -> None:
        """The run ended at ``t_ns``: later calls are ignored; steps whose deadline is after
        ``t_ns`` and have no command are ``pending``."""
        if self.finished_ns is None:
            self.finished_ns = int(t_ns)

    def pending(self) -> int:
        """Unanswered steps whose deadline had not passed when the run ended."""
        if self.finished_ns is None or self.origin_ns is None:
            return 0
        # deadline of step k: due(k + 1) > finished  <=>  k > (finished - origin) / dt - 1
        first_open = max(0, (self.finished_ns - self.origin_ns) // self.dt_ns)
        lo = max(first_open, self.answered_k + 1)
        return max(0, self.last_k - lo + 1)

    def summary(self) -> Dict[str, Any]:
        """Figures in ms and counts (JSON-ready; None where nothing was measured)."""
        missed = self.steps - self.timely - self.pending()
        return {
            "steps": self.steps,
            "dt_ms": self.dt_ns / 1e6,
            "commands": self.latency.count + self.untimed,
            "p50_ms": _ms(self.latency.quantile_ns(0.5)),
            "p99_ms": _ms(self.latency.quantile_ns(0.99)),
            "max_ms": _ms(self.latency.max_ns),
            "missed": missed,
            "stale_steps": self.stale_steps,
            "untimed": self.untimed,
            "pending": self.pending(),
            "period_jitter_ms": _ms(self.jitter.quantile_ns(0.99)),
            "period_jitter_max_ms": _ms(self.jitter.max_ns),
            "publish_lag_p99_ms": _ms(self.lag.quantile_ns(0.99)),
            "publish_lag_max_ms": _ms(self.lag_max_ns),
        }


def format_line(summary: Dict[str, Any]) -> str:
    """The one stdout line ``IBEV_LATENCY {json}``."""
    return LATENCY_PREFIX + json.dumps(summary, sort_keys=False)


def parse_lines(lines: Iterable[str]) -> List[Dict[str, Any]]:
    """Every ``IBEV_LATENCY`` summary in ``lines`` (a log), in order; other lines skipped,
    a malformed summary raises ValueError naming it."""
    out = []
    for line in lines:
        if not line.startswith(LATENCY_PREFIX):
            continue
        try:
            doc = json.loads(line[len(LATENCY_PREFIX):])
        except json.JSONDecodeError as exc:
            raise ValueError(f"malformed {LATENCY_PREFIX.strip()} line {line[:200]!r}: "
                             f"{exc}; accepted one JSON object after the prefix") from None
        if not isinstance(doc, dict):
            raise ValueError(f"{LATENCY_PREFIX.strip()} line {line[:200]!r} is not a JSON "
                             "object")
        out.append(doc)
    return out
