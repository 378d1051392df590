"""The rounds as rows of the database: the triggers that queue one (capacity, bottleneck, request),
queueing, progress, cancelling, and the round as the API and the dashboard show it (queue
position, elapsed time, ETA). The live server, the trainer worker and the faces share these."""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import Engine, func, select, update
from sqlalchemy.orm import Session

from storage.engine import write_transaction
from storage.models import Episode, Evaluation, Frame, TrainingRound
from workflow.records import NotFound, NothingToCancel, latest_rows, one_row
from workflow.scales import route_sets

LOSS_FIELDS = ("epoch", "loss", "l_act", "l_to", "l_brk", "val_da")
"""What a round shows of each epoch's training row (``losses``)."""


@dataclass(frozen=True)
class TriggerConfig:
    """When a round starts (spec section 1, step 5). Validated on construction."""

    capacity: int = 300
    """Capacity: this many intervention frames recorded since the last round."""
    window: int = 8
    """Bottleneck: episodes in the rolling window."""
    rate_rise: float = 0.05
    """Bottleneck: the rolling intervention rate (share of frames) exceeds the rate right
    after the last promotion by this much."""
    ds_drop: float = 10.0
    """Bottleneck: the rolling DS falls this many points below its value after the last
    promotion."""

    def __post_init__(self) -> None:
        if self.capacity < 1 or self.window < 1:
            raise ValueError("capacity and window must be >= 1")
        if not (0.0 < self.rate_rise <= 1.0) or not (0.0 < self.ds_drop <= 100.0):
            raise ValueError("rate_rise must be in (0, 1] and ds_drop in (0, 100]")


class RoundTrigger:
    """Decides when to train: capacity, bottleneck, or on request.

    ``observe(episode)`` feeds each deployment episode's result; ``request()`` asks for a
    round (thread-safe: the REST route and the dashboard only request, the loop consumes);
    ``fired(new_intervention_frames)`` returns the trigger that fires now, if any
    (request > capacity > bottleneck); ``rebase()`` after a promotion makes the next rolling
    window the new reference for the bottleneck."""

    def __init__(self, cfg: TriggerConfig | None = None) -> None:
        self.cfg = cfg or TriggerConfig()
        self._lock = threading.Lock()
        self._requested = False
        self._recent: deque[tuple[float, float]] = deque(maxlen=self.cfg.window)
        self._base: tuple[float, float] | None = None

    def request(self) -> None:
        with self._lock:
            self._requested = True

    def observe(self, ds: float, intervention_frames: int, frames: int) -> None:
        with self._lock:
            self._recent.append((ds, intervention_frames / max(frames, 1)))
            if self._base is None and len(self._recent) == self.cfg.window:
                self._base = self.rolling()

    def rolling(self) -> tuple[float, float]:
        """(mean DS, mean intervention rate) over the window."""
        if not self._recent:
            return (0.0, 0.0)
        n = len(self._recent)
        return (sum(r[0] for r in self._recent) / n, sum(r[1] for r in self._recent) / n)

    def rebase(self) -> None:
        with self._lock:
            self._recent.clear()
            self._base = None

    def fired(self, new_intervention_frames: int) -> str | None:
        with self._lock:
            if self._requested:
                self._requested = False
                return "request"
            if new_intervention_frames >= self.cfg.capacity:
                return "capacity"
            if self._base is not None and len(self._recent) == self.cfg.window:
                ds, rate = self.rolling()
                if (
                    rate > self._base[1] + self.cfg.rate_rise
                    or ds < self._base[0] - self.cfg.ds_drop
                ):
                    return "bottleneck"
            return None


def iv_frames_after(engine: Engine, frame_id: int) -> int:
    with engine.connect() as c:
        return int(
            c.execute(
                select(func.count())
                .select_from(Frame)
                .where(Frame.id > frame_id, Frame.intervention != "none")
            ).scalar_one()
        )


def max_frame_id(engine: Engine) -> int:
    with engine.connect() as c:
        return int(c.execute(select(func.max(Frame.id))).scalar_one() or 0)


def round_out(r: TrainingRound) -> dict:
    """A round as the API and the dashboard show it."""
    from sqlalchemy.orm import object_session

    from storage.lifecycle import queue_position

    m = r.metrics or {}
    hist = m.get("history") or []
    s = object_session(r)
    elapsed, eta, eta_training = _timing(s, r)
    return {
        "id": r.id, "status": r.status, "trigger": r.trigger, "note": m.get("note"),
        "queue_position": queue_position(s, TrainingRound, r)
        if r.status == "queued" and s is not None else None,
        "waiting_for": _waiting_for(s) if r.status == "queued" and s is not None else None,
        "phase": (m.get("progress") or {}).get("phase"), "progress": m.get("progress") or {},
        # The finished epochs' losses as they come (the history is written at the round's end).
        "losses": [{k: h.get(k) for k in LOSS_FIELDS} for h in hist]
        or list((m.get("progress") or {}).get("losses") or []),
        "summary": m.get("summary"), "model_version": r.model_version_id,
        "dataset": r.dataset_snapshot or {}, "cancel_requested": bool(m.get("cancel_requested")),
        "elapsed_s": elapsed, "eta_s": eta, "eta_training_s": eta_training,
        "created_at": r.created_at.isoformat() if r.created_at else None,
        "finished_at": r.finished_at.isoformat() if r.finished_at else None, "error": r.error,
    }  # fmt: skip


def _waiting_for(s: Session) -> str | None:
    """Why a queued round has not started, where the database shows it: a trainer runs one job
    at a time, and an evaluation it runs (the served model's validation, usually: measured
    ahead of the round, which then reuses it) holds the round until it ends."""
    from workflow.evaluations import PREVALIDATION

    ev = s.execute(select(Evaluation.id, Evaluation.suite, Evaluation.model_version_id)
                   .where(Evaluation.status == "running").order_by(Evaluation.id)
                   .limit(1)).first()  # fmt: skip
    if ev is None:
        return None
    if ev.suite == PREVALIDATION:
        return (f"evaluation {ev.id}: the served model's (v{ev.model_version_id}) validation "
                "runs first; the round reuses its result")  # fmt: skip
    return f"evaluation {ev.id} ({ev.suite}) runs first: a trainer runs one job at a time"


def _epoch_s(t: datetime) -> float:
    """A stored time as seconds since the epoch (SQLite hands back naive UTC datetimes)."""
    return (t if t.tzinfo else t.replace(tzinfo=UTC)).timestamp()


def _timing(s: object, r: TrainingRound) -> tuple[float | None, float | None, float | None]:
    """A live round's elapsed time since its trainer started it, the estimated time left [s]
    (from the epochs' pace while training, plus the validation drives, one or two per route as
    pi_opt's result is kept or not, at the last finished round's pace; from the routes' pace
    while validating), and the training time left alone while training (known from the first
    epoch, also in a first round, whose validation has no pace yet). None where nothing is
    known yet."""
    pr = (r.metrics or {}).get("progress") or {}
    start = pr.get("started")
    if not isinstance(start, (int, float)):
        return None, None, None
    end = pr.get("finished") if r.status != "running" else None
    if end is None and r.status != "running" and r.finished_at is not None:
        # Ended without the done phase (cancelled, failed, aborted): its clock stops there.
        end = _epoch_s(r.finished_at)
    if end is None and r.status != "running":
        return None, None, None
    now = float(end) if isinstance(end, (int, float)) else time.time()
    elapsed = round(max(0.0, now - start), 1)
    if r.status != "running":
        return elapsed, None, None
    in_phase = max(0.0, now - float(pr.get("phase_started") or start))
    if pr.get("phase") == "validating":
        driven, done, total = (int(pr.get(k) or 0) for k in
                               ("routes_driven", "routes_done", "routes_total"))  # fmt: skip
        if not driven or not total:
            return elapsed, None, None
        return elapsed, round(in_phase / driven * max(0, total - done), 1), None
    ep, eps = pr.get("epoch"), pr.get("epochs")
    if pr.get("phase") != "training" or not ep or not eps:
        return elapsed, None, None
    # The finished epochs' pace, less the time already spent in the current one (from the phase
    # start, the estimate grew while an epoch ran).
    ended = pr.get("epoch_ended")
    ended = float(ended) if isinstance(ended, (int, float)) else now
    per_epoch = max(0.0, ended - float(pr.get("phase_started") or start)) / ep
    train_left = round(max(0.0, per_epoch * max(0, eps - ep) - max(0.0, now - ended)), 1)
    route_s = None
    if s is not None:
        prev = s.scalars(select(TrainingRound.metrics).where(  # type: ignore[attr-defined]
            TrainingRound.status == "finished", TrainingRound.id < r.id)
            .order_by(TrainingRound.id.desc()).limit(5)).all()  # fmt: skip
        route_s = next((p["progress"]["route_s"] for p in prev
                        if (p or {}).get("progress", {}).get("route_s")), None)  # fmt: skip
    if route_s is None:
        return elapsed, None, train_left  # how long validation takes is not known yet
    drives = pr.get("val_drives") or 2 * len(route_sets(
        ((r.metrics or {}).get("extra") or {}).get("live", {}).get("scale", "smoke"))["validate"])  # fmt: skip
    return elapsed, round(train_left + int(drives) * float(route_s), 1), train_left


def round_history(engine: Engine, limit: int = 30) -> list[dict]:
    """The latest finished rounds, oldest first, for charts: id, validation DS (candidate and
    the model it had to beat), validation DA, promoted, and the intervention rate of the
    supervised frames recorded since the round before (the share of frames a supervisor
    drove: it should fall as the model learns)."""
    from sqlalchemy import case

    with engine.connect() as c:
        rows = c.execute(
            select(TrainingRound.id, TrainingRound.metrics, TrainingRound.dataset_snapshot)
            .where(TrainingRound.status == "finished")
            .order_by(TrainingRound.id.desc())
            .limit(limit)
        ).all()[::-1]
        out, prev = [], 0
        for rid, metrics, snap in rows:
            upto = int((snap or {}).get("max_frame_id") or 0)
            n, iv = c.execute(
                select(
                    func.count(),
                    func.sum(case((Frame.intervention != "none", 1), else_=0)),
                )
                .select_from(Frame)
                .join(Episode)
                .where(Frame.id > prev, Frame.id <= upto, Episode.supervisor.is_not(None))
            ).one()
            sm = (metrics or {}).get("summary") or {}
            out.append({
                "id": rid, "val_ds": sm.get("val_ds"), "val_ds_opt": sm.get("val_ds_opt"),
                "val_da": sm.get("val_da"), "promoted": sm.get("promoted"),
                "intervention_rate": (int(iv or 0) / n) if n else None,
            })  # fmt: skip
            prev = max(prev, upto)
    return out


def queue_round(
    engine: Engine, trigger: str, live: dict, only_one: bool = True, note: str | None = None
) -> int:
    """Queue a round of the live server (``POST /api/training/rounds`` or a trigger) for the
    trainer worker; ``live`` holds what it trains for (``LiveServer.live_spec``): agent, scale,
    mode, margin, models_dir, se_factor, is_tolerance, train_options and fusion. With
    ``only_one`` (the live server's rule) it raises :class:`RoundBusy` while another round is
    queued or running; without, it only appends to the queue (several trainers drain it).
    ``note`` is the requester's own words, kept on the round and shown with it."""
    from storage.models import ROUND_TRIGGER

    if trigger not in ROUND_TRIGGER:
        raise ValueError(f"trigger must be one of {', '.join(ROUND_TRIGGER)}")

    def add(s):
        # One round at a time, checked in the transaction that queues it (REST, the dashboard
        # and the triggers all come through here).
        busy = s.execute(select(TrainingRound.id, TrainingRound.status, TrainingRound.trigger)
                         .where(TrainingRound.status.in_(("queued", "running"))).limit(1)
                         ).first()  # fmt: skip
        if only_one and busy is not None:
            # A user's request goes before an automatic round that no trainer has claimed yet:
            # that one is cancelled (the request trains on the same frames and more). The
            # status guard loses the race to a trainer's claim cleanly.
            superseded = trigger == "request" and busy.trigger != "request" and s.execute(
                update(TrainingRound)
                .where(TrainingRound.id == busy.id, TrainingRound.status == "queued")
                .values(status="cancelled", finished_at=datetime.now(UTC),
                        error="superseded by a requested round")).rowcount == 1  # fmt: skip
            if not superseded:
                raise RoundBusy(f"round {busy.id} is already {busy.status}")
        m = {"extra": {"live": live}, "progress": {"phase": "queued"}}
        if note:
            m["note"] = note
        r = TrainingRound(status="queued", trigger=trigger, metrics=m)
        s.add(r)
        s.flush()
        return r.id

    return write_transaction(engine, add)


def cancel_round(engine: Engine, round_id: int) -> str:
    """Cancel a queued round at once, or ask a running one to stop at its next batch (the
    worker sees ``cancel_requested``). Returns the round's status; raises
    :class:`workflow.records.NotFound` or :class:`workflow.records.NothingToCancel`."""

    def cancel(s: Session) -> str:
        r = s.get(TrainingRound, round_id)
        if r is None:
            raise NotFound(f"no training round {round_id}")
        if r.status == "queued":
            r.status, r.error = "cancelled", "cancelled on request"
            r.finished_at = datetime.now(UTC)
        elif r.status == "running":
            r.metrics = {**(r.metrics or {}), "cancel_requested": True}
        else:
            raise NothingToCancel(f"round {round_id} is {r.status}: nothing to cancel")
        return r.status

    return write_transaction(engine, cancel)


class RoundBusy(RuntimeError):
    """A live round was asked for while another is queued or running."""


def round_progress(engine: Engine, round_id: int, progress: dict) -> None:
    """Merge ``progress`` (phase, epoch, epochs, loss) into a round's metrics."""

    def upd(s):
        r = s.get(TrainingRound, round_id)
        m = dict(r.metrics or {})
        m["progress"] = {**m.get("progress", {}), **progress}
        r.metrics = m

    write_transaction(engine, upd)


def list_rounds(engine: Engine, limit: int) -> list[dict]:
    """The newest ``limit`` rounds as the API and the dashboard show them (:func:`round_out`)."""
    return latest_rows(engine, TrainingRound, round_out, limit)


def get_round(engine: Engine, round_id: int) -> dict:
    """One round (:func:`round_out`); :class:`workflow.records.NotFound` if there is none."""
    return one_row(engine, TrainingRound, round_out, round_id, "training round")
