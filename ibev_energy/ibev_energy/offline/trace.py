"""Per-step trace of a run, streamed to a CSV file, and progress lines on stderr.

A WLTC run at 100 Hz has 180,000 steps; the trace is written as it is produced (row by
row from the reference loop, chunk by chunk from the fused loop), so memory stays bounded
whatever the cycle length.
"""

from __future__ import annotations

import io
import sys
import time
from typing import Optional, Sequence, TextIO

import numpy as np


class TraceWriter:
    """CSV writer with a fixed header; floats are written with 17 significant digits.

    Parameters
    ----------
    path : str or path-like
        File to create (overwritten).
    columns : sequence of str
        Column labels, with units (``t_s``, ``speed_mps`` ...).

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, path, columns: Sequence[str]):
        if len(columns) == 0:
            raise ValueError("columns must name at least one column, got none")
        self.columns = tuple(str(c) for c in columns)
        self.path = path
        self._fh: Optional[TextIO] = open(path, "w", encoding="utf-8", newline="\n")
        self._fh.write(",".join(self.columns) + "\n")
        self.rows = 0

    def _check_open(self) -> TextIO:
        if self._fh is None:
            raise ValueError(f"trace {self.path!s} is closed")
        return self._fh

    def write_row(self, values: Sequence[float]) -> None:
        """Append one row; ``len(values)`` must equal the number of columns."""
        fh = self._check_open()
        if len(values) != len(self.columns):
            raise ValueError(f"row has {len(values)} values, the trace has "
                             f"{len(self.columns)} columns ({', '.join(self.columns)})")
        fh.write(",".join(repr(float(v)) for v in values) + "\n")
        self.rows += 1

    def write_rows(self, block: np.ndarray) -> None:
        """Append a block of rows, shape (n_rows, n_columns)."""
        fh = self._check_open()
        block = np.asarray(block, dtype=float)
        if block.ndim != 2 or block.shape[1] != len(self.columns):
            raise ValueError(f"block must have shape (n, {len(self.columns)}), got {block.shape}")
        if block.shape[0] == 0:
            return
        buf = io.StringIO()
        np.savetxt(buf, block, delimiter=",", fmt="%.17g")
        fh.write(buf.getvalue())
        self.rows += block.shape[0]

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> "TraceWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_trace(path) -> dict:
    """Read a trace back as ``{column: ndarray}`` (for tests and quick analysis)."""
    with open(path, encoding="utf-8") as fh:
        header = fh.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, j] for j, name in enumerate(header)}


class Progress:
    """Throttled progress lines on a stream (stderr by default).

    Nothing is printed during the first ``quiet_for_s`` seconds, so short runs stay
    silent; after that at most one line every ``every_s`` seconds, and a final line.

    Call the instance as ``progress(done_steps, total_steps)``.
    """

    def __init__(self, label: str = "", stream: Optional[TextIO] = None,
                 quiet_for_s: float = 2.0, every_s: float = 1.0, clock=time.perf_counter):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.quiet_for_s = float(quiet_for_s)
        self.every_s = float(every_s)
        self._clock = clock
        self._t0 = clock()
        self._last = None
        self.lines = 0

    def __call__(self, done: int, total: int) -> None:
        now = self._clock()
        elapsed = now - self._t0
        final = done >= total
        if elapsed < self.quiet_for_s and not (final and self.lines):
            return
        if not final and self._last is not None and now - self._last < self.every_s:
            return
        self._last = now
        share = 100.0 * done / total if total else 100.0
        prefix = f"{self.label}: " if self.label else ""
        self.stream.write(f"[ibev-sim] {prefix}step {done}/{total} ({share:5.1f} %) "
                          f"{elapsed:6.1f} s\n")
        self.stream.flush()
        self.lines += 1
