"""The frame writer: a background thread that commits frames in batches, so the control loop
never waits on the database.

``submit(row)`` never blocks. Rows go to a bounded queue; a writer thread drains it and commits
batches (up to ``batch`` rows, or whatever arrived within ``flush_interval``).

**Full-queue policy.** When the queue is full, an *unlabelled* frame (no intervention) is dropped
and counted in ``stats.dropped_unlabelled`` (and ``submit`` returns False); a *labelled* frame
(prompt or manual intervention: a corrective pair) is never dropped: it goes to an unbounded
overflow list that the writer drains first. Losing a few unlabelled frames under overload costs
little (D_Init is regenerable), a lost label is a lost human correction.

**Errors.** A failing commit (disk full, read-only database, lost server) keeps its rows, records
a clear message in ``stats.last_error``, and is retried with backoff; the process keeps running.
``flush()`` waits until everything submitted is committed (or the timeout passes) and ``close()``
flushes before stopping, so a clean shutdown loses nothing.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from sqlalchemy import Engine, insert
from sqlalchemy.exc import SQLAlchemyError

from sim.vocab import INTERVENTIONS, N_TARGETS, VIEWS
from storage.engine import explain_db_error
from storage.models import Frame


class MalformedRecord(ValueError):
    """A frame row that fails validation (the reason is the message)."""


def _vec(name: str, v: object, n: int | None = None) -> tuple[float, ...]:
    if not isinstance(v, list | tuple):
        raise MalformedRecord(f"{name} must be a sequence of numbers, got {type(v).__name__}")
    try:
        out = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise MalformedRecord(f"{name} must hold numbers") from None
    if n is not None and len(out) != n:
        raise MalformedRecord(f"{name} must have {n} values, got {len(out)}")
    if not all(math.isfinite(x) for x in out):
        raise MalformedRecord(f"{name} must be finite")
    return out


@dataclass(frozen=True)
class FrameRow:
    """One frame as stored. Validated on construction (raises :class:`MalformedRecord`)."""

    episode_id: int
    index: int
    """Control step (15 Hz)."""
    time: float
    """Simulation time [s]."""
    motion: tuple[float, ...]
    """Motion state vector (``sim.vocab.MOTION_FIELDS`` order, 12 values)."""
    a_base: tuple[float, float, float]
    """[steer in -1..1, throttle 0..1, brake 0..1] proposed by the running policy."""
    a_human: tuple[float, float, float] | None
    """The supervisor's action, or None without intervention."""
    a_exec: tuple[float, float, float]
    """The executed action."""
    intervention: str = "none"
    """'none' | 'prompt' | 'manual'."""
    prompt: str | None = None
    instruction: str = ""
    t_value: float = 0.0
    """Trigger T (dimensionless) and its three terms."""
    t_obstacle: float = 0.0
    t_path: float = 0.0
    t_state: float = 0.0
    p_to: float | None = None
    """Takeover probability in [0, 1], when a learned policy ran."""
    uncertainty: float | None = None
    model_version_id: int | None = None
    targets: tuple[float, ...] | None = None
    """Route target points in the ego frame: ``N_TARGETS`` ``(forward, right)`` pairs [m],
    flattened (``sim.road.plan.RoutePlan.targets``)."""
    a_mobc: tuple[float, float, float] | None = None
    """MOBC's own proposal before the eq. 4 blend, when a learned policy ran."""
    img_left: bytes | None = None
    """JPEG bytes (about 6-9 kB at 256x144, quality 85)."""
    img_middle: bytes | None = None
    img_right: bytes | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.episode_id, int) or self.episode_id <= 0:
            raise MalformedRecord(f"episode_id must be a positive int, got {self.episode_id!r}")
        if not isinstance(self.index, int) or self.index < 0:
            raise MalformedRecord(f"index must be a non-negative int, got {self.index!r}")
        if not isinstance(self.time, int | float) or not math.isfinite(self.time) or self.time < 0:
            raise MalformedRecord(f"time must be a finite number >= 0, got {self.time!r}")
        object.__setattr__(self, "motion", _vec("motion", self.motion))
        for name in ("a_base", "a_exec"):
            object.__setattr__(self, name, _check_action(name, getattr(self, name)))
        if self.intervention not in INTERVENTIONS:
            raise MalformedRecord(
                f"intervention must be one of {INTERVENTIONS}, got {self.intervention!r}"
            )
        if self.intervention == "none":
            if self.a_human is not None:
                raise MalformedRecord("a_human is set but intervention is 'none'")
        else:
            if self.a_human is None:
                raise MalformedRecord(f"intervention {self.intervention!r} needs a_human")
            object.__setattr__(self, "a_human", _check_action("a_human", self.a_human))
        if self.targets is not None:
            object.__setattr__(self, "targets", _vec("targets", self.targets, 2 * N_TARGETS))
        if self.a_mobc is not None:
            object.__setattr__(self, "a_mobc", _check_action("a_mobc", self.a_mobc))
        if self.p_to is not None and not (0.0 <= self.p_to <= 1.0):
            raise MalformedRecord(f"p_to must be in [0, 1], got {self.p_to!r}")
        for name in ("t_value", "t_obstacle", "t_path", "t_state"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise MalformedRecord(f"{name} must be finite, got {v!r}")
        for name in (f"img_{v}" for v in VIEWS):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, bytes) or not v.startswith(b"\xff\xd8")):
                raise MalformedRecord(f"{name} must be JPEG bytes")

    @property
    def labelled(self) -> bool:
        return self.intervention != "none"

    def to_row(self) -> dict:
        return {
            "episode_id": self.episode_id,
            "index": self.index,
            "time": self.time,
            "motion": list(self.motion),
            "a_base": list(self.a_base),
            "a_human": list(self.a_human) if self.a_human is not None else None,
            "a_exec": list(self.a_exec),
            "intervention": self.intervention,
            "prompt": self.prompt,
            "instruction": self.instruction,
            "t_value": self.t_value,
            "t_obstacle": self.t_obstacle,
            "t_path": self.t_path,
            "t_state": self.t_state,
            "p_to": self.p_to,
            "uncertainty": self.uncertainty,
            "model_version_id": self.model_version_id,
            "targets": list(self.targets) if self.targets is not None else None,
            "a_mobc": list(self.a_mobc) if self.a_mobc is not None else None,
            "img_left": self.img_left,
            "img_middle": self.img_middle,
            "img_right": self.img_right,
        }


def _check_action(name: str, a: object) -> tuple[float, float, float]:
    s, t, b = _vec(name, a, 3)
    if not (-1.0 <= s <= 1.0 and 0.0 <= t <= 1.0 and 0.0 <= b <= 1.0):
        raise MalformedRecord(
            f"{name} out of range: steer in [-1,1], throttle and brake in [0,1], got {a!r}"
        )
    return (s, t, b)


@dataclass
class WriterStats:
    submitted: int = 0
    written: int = 0
    dropped_unlabelled: int = 0
    overflow_peak: int = 0
    batches: int = 0
    errors: int = 0
    last_error: str | None = None


@dataclass
class FrameWriter:
    """Background batch writer (see the module docstring)."""

    engine: Engine
    max_queue: int = 2048
    batch: int = 128
    flush_interval: float = 0.2
    stats: WriterStats = field(default_factory=WriterStats)

    def __post_init__(self) -> None:
        if self.max_queue < 1 or self.batch < 1:
            raise ValueError("max_queue and batch must be >= 1")
        self._q: queue.Queue[FrameRow] = queue.Queue(maxsize=self.max_queue)
        self._overflow: deque[FrameRow] = deque()
        self._lock = threading.Lock()
        self._pending = 0  # submitted and not yet committed
        self._idle = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="frame-writer", daemon=True)
        self._thread.start()

    def submit(self, row: FrameRow) -> bool:
        """Queue a row; never blocks. Returns False if it was dropped (unlabelled, queue full)."""
        if not isinstance(row, FrameRow):
            raise MalformedRecord(
                f"FrameWriter.submit expects a FrameRow, got {type(row).__name__}"
            )
        with self._lock:
            self.stats.submitted += 1
            self._pending += 1
        try:
            self._q.put_nowait(row)
            return True
        except queue.Full:
            with self._lock:
                if row.labelled:
                    self._overflow.append(row)
                    self.stats.overflow_peak = max(self.stats.overflow_peak, len(self._overflow))
                    return True
                self.stats.dropped_unlabelled += 1
                self._pending -= 1
                self._idle.notify_all()
            return False

    def flush(self, timeout: float = 30.0) -> bool:
        """Wait until every submitted row is committed; False on timeout (rows are kept)."""
        deadline = time.monotonic() + timeout
        with self._idle:
            while self._pending > 0:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(min(left, 0.1))
        return True

    def close(self, timeout: float = 30.0) -> bool:
        """Flush, then stop the thread. Returns whether everything was written."""
        ok = self.flush(timeout)
        self._stop.set()
        self._thread.join(timeout=5.0)
        return ok

    def _take(self) -> list[FrameRow]:
        rows: list[FrameRow] = []
        with self._lock:
            while self._overflow and len(rows) < self.batch:
                rows.append(self._overflow.popleft())
        try:
            if not rows:
                rows.append(self._q.get(timeout=self.flush_interval))
            while len(rows) < self.batch:
                rows.append(self._q.get_nowait())
        except queue.Empty:
            pass
        return rows

    def _run(self) -> None:
        backoff = 0.05
        rows: list[FrameRow] = []
        while True:
            if not rows:
                if self._stop.is_set() and self._q.empty() and not self._overflow:
                    return
                rows = self._take()
                if not rows:
                    continue
            try:
                with self.engine.begin() as conn:
                    conn.execute(insert(Frame), [r.to_row() for r in rows])
            except SQLAlchemyError as e:
                with self._lock:
                    self.stats.errors += 1
                    self.stats.last_error = _explain(e, self.engine)
                if self._stop.is_set() and backoff > 2.0:
                    return  # shutting down and the database stays unwritable: give up, rows kept
                time.sleep(backoff)
                backoff = min(backoff * 2, 5.0)
                continue
            backoff = 0.05
            with self._lock:
                self.stats.written += len(rows)
                self.stats.batches += 1
                self._pending -= len(rows)
                self._idle.notify_all()
            rows = []

    @property
    def unwritten(self) -> int:
        """Rows submitted but not yet committed."""
        with self._lock:
            return self._pending


def _explain(e: SQLAlchemyError, engine: Engine) -> str:
    return f"{explain_db_error(e, engine.url)}; frames are kept in memory and retried"
