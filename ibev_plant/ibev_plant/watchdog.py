"""The plant's command watchdog: no valid command for too long means the safe command.

Armed by the first valid command (a slow start-up never trips it). When no valid command
has arrived for ``timeout_s`` of steady-clock time, it trips once; the plant then applies
the safe command (:data:`ibev_plant.integrate.COAST_U_C`). In sim mode that ends the run as
a fault (``fault`` says why); in realtime the plant keeps coasting until valid commands
return, and the watchdog is back under control. Pure bookkeeping: the node supplies the
times, logs and integrates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass
class CommandWatchdog:
    """State of the command watchdog (times in steady-clock s; ``timeout_s`` 0: off)."""

    timeout_s: float
    #: time of the last valid command (None: not armed yet)
    last_valid_s: Optional[float] = None
    tripped: bool = False
    trips: int = 0
    #: sim: why the run ended on the safe command (None: it did not)
    fault: Optional[str] = None

    def feed(self, now_s: float) -> Optional[float]:
        """A valid command arrived: (re)arm. Returns the seconds without one if this ends a
        trip (realtime: back under control), else None."""
        recovered_after_s = None
        if self.tripped and self.fault is None:
            self.tripped = False
            recovered_after_s = now_s - self.last_valid_s
        self.last_valid_s = now_s
        return recovered_after_s

    def restart(self, now_s: float) -> None:
        """A wait that was not for a command ended (a step held for a reader): count anew."""
        if self.last_valid_s is not None:
            self.last_valid_s = max(self.last_valid_s, now_s)

    def overdue_s(self, now_s: float) -> Optional[float]:
        """Seconds without a valid command when that is past ``timeout_s`` (armed, not
        tripped), else None."""
        if self.last_valid_s is None or self.tripped:
            return None
        quiet_s = now_s - self.last_valid_s
        return quiet_s if quiet_s > self.timeout_s else None

    def trip(self) -> None:
        self.tripped = True
        self.trips += 1
