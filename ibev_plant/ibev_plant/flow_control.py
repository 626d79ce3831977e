"""Flow control of the plant in sim mode: a reader outside the lock-step ring keeps up.

The energy monitor is outside the lock-step ring, and a reader that falls more than the QoS
depth (100) behind loses samples. It acknowledges on ``energy/ack`` the stamp of the newest
``plant/energy`` it has taken (t_{j+1}: it has step j). With a window of W > 0 steps the
plant publishes step k only when k - j <= W, else it holds step k until an ack lets it go.

Never a deadlock: flow control is dropped for the rest of the run, once, when
``energy/ack`` has no publisher any more (the monitor is gone) or a step has been held for
``timeout_s`` without ack progress; the run then goes on undisturbed (the monitor counts
what it loses). The end of the cycle never waits. Pure bookkeeping on the steady clock:
the plant node supplies the times and publishes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass
class FlowControl:
    """Window, hold and drop state of the plant's flow control (times in steady-clock s).

    Parameters
    ----------
    window_steps : int
        W: how many steps the plant may run ahead of the newest ack (0: off).
    timeout_s : float
        A step held this long without ack progress drops flow control.
    """

    window_steps: int
    timeout_s: float
    #: newest step whose ``plant/energy`` the reader acknowledged (-1: none yet)
    acked_k: int = -1
    #: step held back for the reader (None: none)
    held_k: Optional[int] = None
    holds: int = 0
    wait_s: float = 0.0
    wait_max_s: float = 0.0
    #: why flow control was dropped (None: it is not)
    dropped: Optional[str] = None
    _since_s: float = 0.0
    _progress_s: float = 0.0

    @property
    def on(self) -> bool:
        return bool(self.window_steps)

    def blocks(self, k: int) -> bool:
        """Step ``k`` must wait: more than the window ahead of the newest ack."""
        return self.on and self.dropped is None and k - self.acked_k > self.window_steps

    def ack(self, done_k: int, now_s: float) -> bool:
        """The reader has step ``done_k``. True if the held step may go out now."""
        if done_k <= self.acked_k:
            return False  # not newer (a newer ack supersedes an older one: not an error)
        self.acked_k = done_k
        self._progress_s = now_s
        return self.held_k is not None and not self.blocks(self.held_k)

    def hold(self, k: int, now_s: float) -> None:
        self.held_k = k
        self._since_s = now_s
        self.holds += 1

    def release(self, now_s: float) -> int:
        """End the hold; returns the held step (to be published)."""
        k, self.held_k = self.held_k, None
        waited_s = now_s - self._since_s
        self.wait_s += waited_s
        self.wait_max_s = max(self.wait_max_s, waited_s)
        return k

    def stalled_s(self, now_s: float) -> Optional[float]:
        """Seconds the held step has waited without ack progress, once past ``timeout_s``."""
        if self.held_k is None or self.dropped is not None:
            return None
        quiet_s = now_s - max(self._since_s, self._progress_s)
        return quiet_s if quiet_s > self.timeout_s else None

    def summary(self) -> str:
        """One line: window, holds, time held, dropped or not."""
        state = f"dropped ({self.dropped})" if self.dropped else "on to the end"
        return (f"flow control: window {self.window_steps} steps, {self.holds} step(s) held "
                f"for the energy monitor, {self.wait_s:.3g} s in total (longest "
                f"{self.wait_max_s:.3g} s); {state}")
