"""Processes that tests start never outlive the test session.

:func:`spawn` starts a process in its own process group and records it. The session's reaper
(installed by ``tests/conftest.py``) stops every recorded group that is still running: at the
end of the session, at interpreter exit, and on SIGTERM or SIGINT sent to pytest (the handler
reaps, then lets the signal do what it did before: SIGINT still interrupts pytest, SIGTERM
still ends it). A group is sent SIGTERM, then SIGKILL if it is still there after a grace period.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import subprocess
import time

_GROUPS: dict[int, subprocess.Popen] = {}
_GRACE_S = 5.0


def spawn(cmd: list[str], **kw) -> subprocess.Popen:
    """``subprocess.Popen(cmd, **kw)`` in a new process group that the reaper stops."""
    p = subprocess.Popen(cmd, start_new_session=True, **kw)
    _GROUPS[p.pid] = p
    return p


def _alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def reap(grace_s: float = _GRACE_S) -> list[int]:
    """Stop every recorded group still running; returns the groups that had to be stopped."""
    left = [g for g in list(_GROUPS) if _alive(g)]
    for g in left:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(g, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while any(_alive(g) for g in left) and time.monotonic() < deadline:
        for g in left:  # collect the leaders, so a dead one is not a zombie that looks alive
            with contextlib.suppress(Exception):
                _GROUPS[g].poll()
        time.sleep(0.05)
    for g in left:
        if _alive(g):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(g, signal.SIGKILL)
    for g in left:
        with contextlib.suppress(Exception):
            _GROUPS[g].wait(5)
    _GROUPS.clear()
    return left


def _on_signal(signum: int, frame) -> None:
    reap()
    previous = _PREVIOUS.get(signum)
    if callable(previous):
        previous(signum, frame)  # SIGINT: pytest's KeyboardInterrupt
        return
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


_PREVIOUS: dict[int, object] = {}


def install() -> None:
    """Reap on SIGTERM, SIGINT and at exit (call once, from the main thread)."""
    for s in (signal.SIGTERM, signal.SIGINT):
        _PREVIOUS[s] = signal.getsignal(s)
        signal.signal(s, _on_signal)
    atexit.register(reap)
