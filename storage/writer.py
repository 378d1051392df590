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

import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from sqlalchemy import Engine, insert
from sqlalchemy.exc import SQLAlchemyError

from storage.engine import explain_db_error
from storage.frame import FrameRow, MalformedRecord
from storage.models import Frame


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
