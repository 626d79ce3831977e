"""Sense-to-actuate latency of a realtime loop, in constant memory (no rclpy).

The plant feeds :class:`LatencyRecorder` with steady-clock times (ns): when it publishes the
sample of step k (``sample_published``) and when it takes the command that answers it, the
command stamped with step k's stamp (``command_taken``). Memory does not grow with the
length of a run: quantiles come from log-spaced histograms (:class:`LogHistogram`), and the
publish times are kept for the last ``window_steps`` steps only.

Definitions (``dt`` the nominal period, ``t_pub(k)`` the publish time of sample k, ``t_0``
the steady-clock origin of the grid ``t_0 + j * dt``: the ``origin_ns`` given, else
``t_pub(0)``). The plant's wall timer ticks on that grid and keeps its phase: a tick that
comes more than a period late makes the timer skip the grid points it missed (no sample
is published in those periods; ``lost_periods``). So sample k+1 is due at the first grid
point after ``t_pub(k)``, the deadline of step k's command:

latency of step k
    ``t_cmd(k) - t_pub(k)``, where ``t_cmd(k)`` is when the first command for step k was
    taken. A command for a step older than the window has no latency (``untimed``; it
    counts as missed).
missed
    Steps whose command was not taken by their deadline, or never (a newer step answered
    first, or the run ended). Steps still within their deadline when
    :meth:`LatencyRecorder.finish` is called are ``pending``, not missed. ``missed_settled``
    counts only steps from ``settle_steps`` on (start-up excluded), ``first_missed_step`` and
    ``last_missed_step`` say where the misses lie.
stale_steps
    Steps whose command was not in when sample k+1 was actually published (the plant
    integrated step k with an older command); close to ``missed``, but a tick that comes
    late gives a late command time to arrive.
period jitter
    ``|t_pub(k) - t_pub(k-1) - dt|`` for consecutive steps (p99 and max): how irregular
    the sample period is (a lost period counts as a deviation of one period).
tick lateness
    ``t_pub(k)`` minus the grid point at or before it: how long after its tick was due the
    sample went out (wake-up and scheduling delay; p50, p99 and max).
lost_periods
    Grid periods without a sample: the grid point of the newest sample minus its step.

Every quantile is the *upper edge* of the histogram bin that holds the nearest-rank order
statistic, capped at the exact maximum: never below the exact value, and at most one bin
above it (a factor ``10 ** (1 / bins_per_decade)``, 2.3 % at the default 100, plus 1 ns of
rounding; below the lowest edge, 1 us for latency, 0.1 us for jitter and lag, the bound is
that edge).
"""

from __future__ import annotations

import bisect
import functools
import json
import math
from typing import Any, Dict, Iterable, List, Optional, Tuple

#: Prefix of the plant's one stdout line with its latency summary (realtime mode).
LATENCY_PREFIX = "IBEV_LATENCY "


@functools.lru_cache(maxsize=16)
def _edges(lo_ns: int, hi_ns: int, bins_per_decade: int) -> Tuple[int, ...]:
    """Bin edges (ns) of :class:`LogHistogram`: bin b holds ``[edges[b-1], edges[b])``."""
    n = int(math.ceil(math.log10(hi_ns / lo_ns) * bins_per_decade - 1e-9))
    return tuple(sorted({int(math.ceil(lo_ns * 10.0 ** (j / bins_per_decade)))
                         for j in range(n)} | {lo_ns, hi_ns}))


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
        self.edges = _edges(int(lo_ns), int(hi_ns), int(bins_per_decade))
        self.counts: List[int] = [0] * (len(self.edges) + 1)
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
        Steady-clock time of grid point 0 (the plant's timer started there; or set later
        with :meth:`start`); default the publish time of sample 0.
    window_steps : int
        Publish times kept (the newest steps): a command for an older step is ``untimed``.
    settle_steps : int
        Steps of start-up left out of ``missed_settled``, ``p99_settled_ms`` and
        ``max_settled_ms``.
    bins_per_decade : int
        Resolution of the quantiles (:class:`LogHistogram`).
    """

    def __init__(self, dt_ns: int, origin_ns: Optional[int] = None, window_steps: int = 4096,
                 settle_steps: int = 0, bins_per_decade: int = 100):
        if int(dt_ns) <= 0:
            raise ValueError(f"dt_ns: {dt_ns}; accepted an integer > 0")
        if int(window_steps) < 2:
            raise ValueError(f"window_steps: {window_steps}; accepted an integer >= 2")
        if int(settle_steps) < 0:
            raise ValueError(f"settle_steps: {settle_steps}; accepted an integer >= 0")
        self.dt_ns = int(dt_ns)
        self.origin_ns: Optional[int] = None if origin_ns is None else int(origin_ns)
        self.window = int(window_steps)
        self.settle_steps = int(settle_steps)
        self._pub_k: List[int] = [-1] * self.window  # ring: step, publish time
        self._pub_t: List[int] = [0] * self.window
        self.latency = LogHistogram(bins_per_decade=bins_per_decade)
        self.latency_settled = LogHistogram(bins_per_decade=bins_per_decade)
        self.jitter = LogHistogram(lo_ns=100, bins_per_decade=bins_per_decade)
        self.tick_late = LogHistogram(lo_ns=100, bins_per_decade=bins_per_decade)
        self.steps = 0  # samples published
        self.last_k = -1  # newest sample published
        self.last_slot = -1  # grid point of the newest sample
        self.answered_k = -1  # newest step a command was taken for
        self.timely = 0  # commands taken by their deadline
        self.timely_settled = 0
        self.untimed = 0  # commands for a step older than the window
        self.stale_steps = 0
        self._missed_lo: Optional[int] = None  # first and last step known missed
        self._missed_hi: Optional[int] = None
        self.finished_ns: Optional[int] = None

    def start(self, origin_ns: int) -> None:
        """Grid point 0 is at ``origin_ns`` (before the first sample)."""
        if self.last_k >= 0:
            raise ValueError(f"start: origin {origin_ns} ns after step {self.last_k} was "
                             "published; accepted only before the first sample")
        self.origin_ns = int(origin_ns)

    def _slot(self, t_ns: int) -> int:
        """Grid point at or before ``t_ns``."""
        return (t_ns - self.origin_ns) // self.dt_ns

    def _deadline_ns(self, t_pub_ns: int) -> int:
        """The first grid point after ``t_pub_ns``: when the next sample is due."""
        return self.origin_ns + (self._slot(t_pub_ns) + 1) * self.dt_ns

    def _mark_missed(self, lo: int, hi: int) -> None:
        if lo > hi:
            return
        self._missed_lo = lo if self._missed_lo is None else min(self._missed_lo, lo)
        self._missed_hi = hi if self._missed_hi is None else max(self._missed_hi, hi)

    def sample_published(self, k: int, t_ns: int) -> None:
        """Sample of step ``k`` published at ``t_ns``: steps 0, 1, 2, ... in order."""
        k, t = int(k), int(t_ns)
        if k != self.last_k + 1:
            raise ValueError(f"sample_published: step {k} after step {self.last_k}; accepted "
                             f"step {self.last_k + 1} (the next)")
        if self.finished_ns is not None:
            return
        if self.origin_ns is None:
            self.origin_ns = t
        if self.last_k >= 0:
            prev_t = self._pub_t[self.last_k % self.window]
            self.jitter.add(abs(t - prev_t - self.dt_ns))
            if self.answered_k < self.last_k:
                self.stale_steps += 1  # step last_k was integrated without its answer
        slot = self._slot(t)
        self.tick_late.add(max(0, t - self.origin_ns - slot * self.dt_ns))
        self.last_slot = max(self.last_slot, slot)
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
        self._mark_missed(self.answered_k + 1, k - 1)  # skipped: can never be answered now
        self.answered_k = k
        if self._pub_k[k % self.window] != k:
            self.untimed += 1  # its publish time has left the window
            self._mark_missed(k, k)
            return True
        t_pub = self._pub_t[k % self.window]
        latency_ns = max(0, t - t_pub)
        self.latency.add(latency_ns)
        settled = k >= self.settle_steps
        if settled:
            self.latency_settled.add(latency_ns)
        if t <= self._deadline_ns(t_pub):
            self.timely += 1
            self.timely_settled += settled
        else:
            self._mark_missed(k, k)
        return True

    def finish(self, t_ns: int) -> None:
        """The run ended at ``t_ns``: later calls are ignored; unanswered steps whose deadline
        is after ``t_ns`` are ``pending``."""
        if self.finished_ns is None:
            self.finished_ns = int(t_ns)

    def _first_pending(self) -> int:
        """First step of the unanswered tail that was still within its deadline at the end
        (``last_k + 1`` when none is)."""
        k = self.last_k
        if self.finished_ns is None or self.origin_ns is None:
            return k + 1
        # deadlines grow with k: walk back from the newest while the deadline is open
        while k > self.answered_k and self._pub_k[k % self.window] == k and \
                self._deadline_ns(self._pub_t[k % self.window]) > self.finished_ns:
            k -= 1
        return k + 1

    def summary(self) -> Dict[str, Any]:
        """Figures in ms and counts (JSON-ready; None where nothing was measured)."""
        first_pending = self._first_pending()
        pending = self.last_k + 1 - first_pending
        missed_lo, missed_hi = self._missed_lo, self._missed_hi
        if self.finished_ns is not None and self.answered_k + 1 < first_pending:
            # the unanswered tail before the pending steps: never answered
            lo, hi = self.answered_k + 1, first_pending - 1
            missed_lo = lo if missed_lo is None else min(missed_lo, lo)
            missed_hi = hi if missed_hi is None else max(missed_hi, hi)
        settled_steps = max(0, first_pending - self.settle_steps)  # not pending, not start-up
        return {
            "steps": self.steps,
            "dt_ms": self.dt_ns / 1e6,
            "commands": self.latency.count + self.untimed,
            "p50_ms": _ms(self.latency.quantile_ns(0.5)),
            "p99_ms": _ms(self.latency.quantile_ns(0.99)),
            "max_ms": _ms(self.latency.max_ns),
            "missed": self.steps - self.timely - pending,
            "missed_settled": settled_steps - self.timely_settled,
            "first_missed_step": missed_lo,
            "last_missed_step": missed_hi,
            "settle_steps": self.settle_steps,
            "p99_settled_ms": _ms(self.latency_settled.quantile_ns(0.99)),
            "max_settled_ms": _ms(self.latency_settled.max_ns),
            "stale_steps": self.stale_steps,
            "untimed": self.untimed,
            "pending": pending,
            "lost_periods": max(0, self.last_slot - self.last_k),
            "period_jitter_ms": _ms(self.jitter.quantile_ns(0.99)),
            "period_jitter_max_ms": _ms(self.jitter.max_ns),
            "tick_late_p50_ms": _ms(self.tick_late.quantile_ns(0.5)),
            "tick_late_p99_ms": _ms(self.tick_late.quantile_ns(0.99)),
            "tick_late_max_ms": _ms(self.tick_late.max_ns),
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
