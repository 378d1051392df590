"""The live loop's recorder: a thread between the loop and the database.

The loop thread only :meth:`LiveRecorder.put` s messages (never blocks: an unbounded queue whose
depth is a metric); this thread turns them into rows with the same
:class:`workflow.recording.EpisodeRecorder` and :func:`workflow.recording.frame_row` that ``collect``
and ``rounds`` use (JPEG encoding happens here, not on the tick), and stores the supervision
state machine's transitions with their episode. Messages of one episode arrive in order, so
"the current episode" is the one of the latest ``begin``.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy import Engine, insert

from storage.engine import write_transaction
from storage.models import SupervisionEvent
from workflow.recording import EpisodeRecorder, frame_row

if TYPE_CHECKING:
    from sim.hil.episode import EpisodeResult, FrameRecord
    from workflow.control import Transition


@dataclass(frozen=True)
class Begin:
    episode: dict
    """Episode columns (route, agent, supervisor, mode, seed, model_version_id)."""


@dataclass(frozen=True)
class FrameMsg:
    record: FrameRecord
    model_version: int | None
    """The model version that drove the frame."""


@dataclass(frozen=True)
class EventMsg:
    transition: Transition


@dataclass(frozen=True)
class Finish:
    result: EpisodeResult


@dataclass(frozen=True)
class Abort:
    reason: str


_STOP = object()


class LiveRecorder:
    """See the module docstring. ``episode_id`` is the database id of the episode being
    recorded (None before its row exists)."""

    def __init__(self, engine: Engine, quality: int = 85, station: str | None = None) -> None:
        self.engine = engine
        self.quality = quality
        self.station = station
        self._q: queue.Queue = queue.Queue()
        self._rec: EpisodeRecorder | None = None
        self._events: list[dict] = []
        self.episode_id: int | None = None
        self.frames_submitted = 0
        self.errors = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name="live-recorder", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def put(self, msg: object) -> None:
        """From the loop thread: never blocks."""
        self._q.put_nowait(msg)

    @property
    def depth(self) -> int:
        """Messages waiting, plus frames submitted and not yet committed."""
        rec = self._rec
        return self._q.qsize() + (rec.writer.unwritten if rec and rec.writer else 0)

    def stop(self, timeout: float = 30.0) -> None:
        """Drain the queue, abort the episode still open ('server stopped'), join."""
        self._q.put(_STOP)
        self._thread.join(timeout)

    def _flush_events(self) -> None:
        if not self._events:
            return
        rows = list(self._events)
        write_transaction(self.engine, lambda s: s.execute(insert(SupervisionEvent), rows))
        del self._events[: len(rows)]  # only once committed: a failed write keeps them

    def _handle(self, msg: object) -> None:
        if isinstance(msg, Begin):
            if self._rec is not None:  # the loop always closes first; be safe anyway
                self._close(Abort("superseded"))
            rec = EpisodeRecorder(self.engine)
            delay = 0.1
            while True:  # no episode row, no frames: wait for the database, keep the queue
                try:
                    self.episode_id = rec.begin(**msg.episode, station=self.station)
                    break
                except Exception as e:  # noqa: BLE001
                    self.errors += 1
                    self.last_error = f"cannot start the episode row: {type(e).__name__}: {e}"
                    time.sleep(delay)
                    delay = min(delay * 2, 5.0)
            self._rec = rec
        elif isinstance(msg, FrameMsg):
            if self._rec is None or self.episode_id is None:
                return
            self._rec.submit(
                frame_row(msg.record, self.episode_id, self.quality, msg.model_version)
            )
            self.frames_submitted += 1
        elif isinstance(msg, EventMsg):
            if self.episode_id is None:
                return
            t = msg.transition
            self._events.append(
                {
                    "episode_id": self.episode_id,
                    "frame": t.frame,
                    "time": t.time,
                    "event": t.event,
                    "src": t.src.value,
                    "dst": t.dst.value,
                    "detail": t.detail,
                }  # fmt: skip
            )
            self._flush_events()  # rare (a few a minute): each is committed at once
        elif isinstance(msg, Finish | Abort):
            self._close(msg)

    def _close(self, msg: Finish | Abort) -> None:
        rec, self._rec = self._rec, None
        try:
            self._flush_events()
        finally:
            if rec is not None:
                if isinstance(msg, Finish):
                    rec.finish(msg.result)
                else:
                    rec.abort("aborted", msg.reason)
            self.episode_id = None

    def _run(self) -> None:
        while True:
            msg = self._q.get()
            if msg is _STOP:
                try:
                    self._close(Abort("server stopped"))
                except Exception as e:  # noqa: BLE001  (report, never lose the thread silently)
                    self.errors += 1
                    self.last_error = f"{type(e).__name__}: {e}"
                return
            try:
                self._handle(msg)
            except Exception as e:  # noqa: BLE001
                # One bad write must not stop recording; the error is a metric and in /health.
                self.errors += 1
                self.last_error = f"{type(e).__name__}: {e}"
