"""The realtime start protocol, node side: hold a node's inputs until the run's start.

A driver (or the simulated plant) publishes ``plant/start`` once, latched, before its first
sample: its stamp ``t_0`` is the stamp of step 0, and step k is stamped
``t_0 + k * dt_ns``. A node takes its step 0 from that message alone, never from the first
stamp it happens to see. DDS orders nothing across topics, so a sample can reach a node
before ``plant/start`` does: :class:`StartGate` holds such messages, in arrival order, and
hands them to their callbacks once the start is known. A sample stamped before ``t_0`` is
then rejected as ``stale`` by the node's input checks (counted, as any rejection).

The hold is bounded (:data:`HOLD_MAX` messages): beyond it the oldest held message is
dropped and counted in :attr:`StartGate.dropped`; the steps it carried are then missing
downstream, and the energy monitor counts them (``lossless: false``).
"""

from __future__ import annotations

import collections
import time
from typing import Any, Callable, Deque, Optional, Tuple

#: Messages a node holds while it waits for ``plant/start``: 10 s of a 100 Hz loop over the
#: six topics a node reads at most (assumed: a driver's start reaches every node well
#: within that).
HOLD_MAX = 6000


class StartGate:
    """Holds messages until :meth:`open` is called with the run's ``t_0``.

    Parameters
    ----------
    max_held : int
        At most this many messages are held (:data:`HOLD_MAX`); the oldest goes first.
    now_s : callable
        Monotonic clock (tests may inject one).
    """

    def __init__(self, max_held: int = HOLD_MAX, now_s: Callable[[], float] = time.monotonic):
        if int(max_held) < 1:
            raise ValueError(f"max_held: {max_held}, accepted an integer >= 1")
        self.max_held = int(max_held)
        self.now_s = now_s
        #: ``t_0`` in ns once the start is known (None before)
        self.start_ns: Optional[int] = None
        self._held: Deque[Tuple[Callable[[Any], None], Any]] = collections.deque()
        #: held messages dropped because the hold was full
        self.dropped = 0
        #: messages held and handed on at the start
        self.replayed = 0
        self._first_held_s: Optional[float] = None

    @property
    def held(self) -> int:
        """Messages held now."""
        return len(self._held)

    def waiting_s(self) -> float:
        """How long the oldest held message has waited (0 when nothing is held)."""
        if self.start_ns is not None or self._first_held_s is None:
            return 0.0
        return self.now_s() - self._first_held_s

    def wrap(self, callback: Callable[[Any], None]) -> Callable[[Any], None]:
        """``callback`` behind the gate: called at once after the start, held before it."""

        def gated(msg: Any) -> None:
            if self.start_ns is not None:
                callback(msg)
                return
            if self._first_held_s is None:
                self._first_held_s = self.now_s()
            if len(self._held) >= self.max_held:
                self._held.popleft()
                self.dropped += 1
            self._held.append((callback, msg))

        return gated

    def open(self, start_ns: int) -> int:
        """Fix ``t_0`` and hand every held message to its callback, in arrival order.

        Returns the number handed on. A second call is an error (the start is sent once).
        """
        if self.start_ns is not None:
            raise RuntimeError(f"the start gate is open already (t_0 = {self.start_ns} ns)")
        self.start_ns = int(start_ns)
        n = 0
        while self._held:
            callback, msg = self._held.popleft()
            callback(msg)
            n += 1
        self.replayed += n
        return n
