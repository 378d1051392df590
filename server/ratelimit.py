"""Per-connection message limits of the WebSockets (issue "guard" 4): one client flooding its
socket must not take the event loop's (and, through the GIL, the loop thread's) time.

A token bucket refills at ``rate`` messages/s up to ``burst``; a message that finds it empty is
dropped unread (not parsed, not handled). Dropped messages fill a second bucket that leaks at
``rate``/s: a client that keeps sending at more than twice its rate fills it to ``burst`` and
is closed with :data:`CLOSE_CODE`; one a little over its rate is only throttled. (Counting
drops "in a row" instead never closes a flood: every refill token breaks the row.)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

CLOSE_CODE = 1008
"""WebSocket close code for a client over its limit (RFC 6455: policy violation)."""


@dataclass
class RateLimit:
    """A token bucket for one connection (module docstring)."""

    rate: float
    """Sustained messages per second."""
    burst: float
    """Messages a client may send at once (the bucket's size)."""
    clock: Callable[[], float] = time.monotonic
    """Monotonic clock [s] (injectable for tests)."""
    dropped: int = field(default=0, init=False)
    """Messages dropped since the connection opened."""
    _strikes: float = field(default=0.0, init=False)
    _tokens: float = field(default=0.0, init=False)
    _t: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if not (self.rate > 0 and self.burst >= 1):
            raise ValueError("rate must be > 0 and burst >= 1")
        self._tokens, self._t = float(self.burst), self.clock()

    def take(self) -> bool:
        """Spend one message; False: drop it."""
        now = self.clock()
        leak = (now - self._t) * self.rate
        self._tokens = min(self.burst, self._tokens + leak)
        self._strikes = max(0.0, self._strikes - leak)
        self._t = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        self.dropped += 1
        self._strikes += 1.0
        return False

    def peek(self) -> bool:
        """Whether a message now would pass (spends nothing)."""
        return min(self.burst, self._tokens + (self.clock() - self._t) * self.rate) >= 1.0

    @property
    def abusive(self) -> bool:
        """Drops beyond what the leak carries away reached ``burst``: close the connection."""
        return self._strikes >= self.burst

    def reason(self) -> str:
        return f"too many messages (limit {self.rate:g}/s, burst {self.burst:g})"
