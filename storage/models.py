"""SQLAlchemy 2.x models of the corrective-pair log.

* ``Episode``: one drive of one route (live or headless) with its scores and infraction log.
* ``Frame``: one control step: motion state, ``a_base`` / ``a_human`` / ``a_exec``, intervention
  type and prompt, T and its terms, P_to, uncertainty, model version, and the three camera views
  as JPEG bytes.
* ``TrainingRound`` and ``ModelVersion``: the trainer's rounds and the models they produce;
  ``ModelActivation``: every activation of a version, the undo stack of roll back.
* ``Evaluation``: a suite run with per-route results.

Intervention segments (contiguous runs of intervention frames) are queried from ``Frame`` by
:func:`storage.queries.intervention_segments`.
"""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

RELABEL = "relabel"
"""The D_IA type of a frame a reviewer marked afterwards as "should have intervened"
(:class:`Relabel`); the frame's own ``intervention`` (what happened live) stays as recorded."""
EPISODE_STATUS = ("running", "finished", "aborted", "failed")
"""``running`` while recorded; ``finished`` when scored; ``aborted`` when stopped early (a
signal, a dead owner found by :func:`storage.lifecycle.recover`); ``failed`` on an error. Only
``finished`` episodes are scored drives; the committed frames of all of them are valid
corrective pairs (:mod:`storage.datasets`)."""
ROUND_STATUS = ("queued", "running", "finished", "failed", "aborted", "cancelled")
ROUND_TRIGGER = ("capacity", "bottleneck", "request")
MODEL_STATUS = ("candidate", "active", "retired", "rejected")
EVALUATION_STATUS = ("queued", "running", "finished", "failed", "aborted")


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class Episode(Base):
    __tablename__ = "episodes"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    route: Mapped[str] = mapped_column(String(64), index=True)
    agent: Mapped[str] = mapped_column(String(64))
    supervisor: Mapped[str | None] = mapped_column(String(64))
    """Human user name, or a simulated profile (``sim:experienced``)."""
    station: Mapped[str | None] = mapped_column(String(64), index=True)
    """The supervisor station that recorded it (``HILOBC_STATION``); None for headless runs."""
    model_version_id: Mapped[int | None] = mapped_column(ForeignKey("model_versions.id"))
    mode: Mapped[str] = mapped_column(String(16))
    """'live' | 'headless' | 'dart'."""
    status: Mapped[str] = mapped_column(String(16), default="running", index=True)
    """One of ``EPISODE_STATUS``."""
    owner: Mapped[str | None] = mapped_column(String(128))
    """The recording process (``host:pid:start``, :func:`storage.lifecycle.owner_token`)."""
    seed: Mapped[int] = mapped_column(Integer, default=0)
    started_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    ds: Mapped[float | None] = mapped_column(Float)
    rc: Mapped[float | None] = mapped_column(Float)
    is_: Mapped[float | None] = mapped_column("is", Float)
    failure: Mapped[str | None] = mapped_column(String(32))
    infractions: Mapped[list] = mapped_column(JSON, default=list)
    """The infraction log: ``[{frame, time, type, x, y, detail}, ...]``."""
    budget: Mapped[int | None] = mapped_column(Integer)
    """The supervisor's intervention-frame cap the episode ran under (a collection-wide cap
    for ``hilobc collect --budget``); None = unlimited or unsupervised."""

    frames: Mapped[list[Frame]] = relationship(
        back_populates="episode", cascade="all, delete-orphan"
    )


class Frame(Base):
    __tablename__ = "frames"
    __table_args__ = (
        UniqueConstraint("episode_id", "index", name="uq_frame_episode_index"),
        Index("ix_frames_intervention", "episode_id", "intervention"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode_id: Mapped[int] = mapped_column(
        ForeignKey("episodes.id", ondelete="CASCADE"), index=True
    )
    index: Mapped[int] = mapped_column(Integer)
    """Control step (15 Hz)."""
    time: Mapped[float] = mapped_column(Float)
    """Simulation time [s]."""
    motion: Mapped[list] = mapped_column(JSON)
    """The motion state vector, in ``sim.vocab.MOTION_FIELDS`` order."""
    a_base: Mapped[list] = mapped_column(JSON)
    """[steer, throttle, brake]."""
    a_human: Mapped[list | None] = mapped_column(JSON)
    a_exec: Mapped[list] = mapped_column(JSON)
    intervention: Mapped[str] = mapped_column(String(8), default="none")
    prompt: Mapped[str | None] = mapped_column(Text)
    instruction: Mapped[str] = mapped_column(Text, default="")
    t_value: Mapped[float] = mapped_column(Float)
    t_obstacle: Mapped[float] = mapped_column(Float)
    t_path: Mapped[float] = mapped_column(Float)
    t_state: Mapped[float] = mapped_column(Float)
    p_to: Mapped[float | None] = mapped_column(Float)
    uncertainty: Mapped[float | None] = mapped_column(Float)
    model_version_id: Mapped[int | None] = mapped_column(Integer)
    targets: Mapped[list | None] = mapped_column(JSON(none_as_null=True))
    """Route target points in the ego frame, ``(forward, right)`` pairs [m]
    (``sim.vocab.TARGET_DISTANCES``); None on frames recorded before they were stored."""
    a_mobc: Mapped[list | None] = mapped_column(JSON(none_as_null=True))
    """MOBC's own proposal [steer, throttle, brake] before eq. 4 (None without MOBC)."""
    img_left: Mapped[bytes | None] = mapped_column(LargeBinary)
    """JPEG bytes of the left camera view."""
    img_middle: Mapped[bytes | None] = mapped_column(LargeBinary)
    img_right: Mapped[bytes | None] = mapped_column(LargeBinary)

    episode: Mapped[Episode] = relationship(back_populates="frames")


class ModelVersion(Base):
    __tablename__ = "model_versions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    checkpoint_path: Mapped[str] = mapped_column(Text)
    sha256: Mapped[str] = mapped_column(String(64))
    config: Mapped[dict] = mapped_column(JSON, default=dict)
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("model_versions.id"))
    metrics: Mapped[dict] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(String(16), default="candidate")
    """One of ``MODEL_STATUS``; exactly one version is ``active`` at a time."""
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class SupervisionEvent(Base):
    """One transition of the live supervision state machine (``workflow.control``), stored with
    the frame it happened on: an alert, a takeover, a prompt, a release, a deadman stop, a
    re-arm."""

    __tablename__ = "supervision_events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode_id: Mapped[int] = mapped_column(
        ForeignKey("episodes.id", ondelete="CASCADE"), index=True
    )
    frame: Mapped[int] = mapped_column(Integer)
    """The frame index the transition applies from."""
    time: Mapped[float] = mapped_column(Float)
    """Simulation time [s]."""
    event: Mapped[str] = mapped_column(String(16))
    """What happened ('alert', 'takeover', 'prompt', 'release', 'deadman', ...)."""
    src: Mapped[str] = mapped_column(String(24))
    """The phase before."""
    dst: Mapped[str] = mapped_column(String(24))
    """The phase after."""
    detail: Mapped[str | None] = mapped_column(Text)
    """The prompt text, the user, or why (for example the silence before a deadman stop)."""


class Relabel(Base):
    """A reviewer's mark on a recorded span: "the supervisor should have intervened here", with
    the corrective action or command (pre-intervention relabelling, as in Sirius). The span's
    frames that nobody corrected live enter D_IA as type :data:`RELABEL`
    (``storage.datasets``); the frames themselves are not changed."""

    __tablename__ = "relabels"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode_id: Mapped[int] = mapped_column(
        ForeignKey("episodes.id", ondelete="CASCADE"), index=True
    )
    start: Mapped[int] = mapped_column(Integer)
    """First frame index of the span."""
    end: Mapped[int] = mapped_column(Integer)
    """Frame index one past the span's last."""
    reviewer: Mapped[str] = mapped_column(String(64))
    action: Mapped[list | None] = mapped_column(JSON(none_as_null=True))
    """The corrective action [steer, throttle, brake] for every frame of the span, or None."""
    command: Mapped[str | None] = mapped_column(Text)
    """The corrective command (parser text), or None. A command alone labels P_to (the
    takeover was due) but not the action heads: no action was demonstrated."""
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class ModelActivation(Base):
    """One activation of a model version (the registry's undo stack, ``storage.registry``)."""

    __tablename__ = "model_activations"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    model_version_id: Mapped[int] = mapped_column(ForeignKey("model_versions.id"), index=True)
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    reason: Mapped[str] = mapped_column(String(32))
    """'pretrain' | 'promote' | 'activate'."""
    undone: Mapped[bool] = mapped_column(default=False)
    """Set when a roll back undid this activation."""


class TrainingRound(Base):
    __tablename__ = "training_rounds"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    """One of ``ROUND_STATUS``."""
    owner: Mapped[str | None] = mapped_column(String(128))
    """The process running the round (``host:pid:start``)."""
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    """The owner's last heartbeat while running (its lease: ``storage.lifecycle.LEASE_S``)."""
    trigger: Mapped[str] = mapped_column(String(16))
    dataset_snapshot: Mapped[dict] = mapped_column(JSON, default=dict)
    """What the round trained on: episode ids, frame counts, max frame id."""
    metrics: Mapped[dict] = mapped_column(JSON, default=dict)
    model_version_id: Mapped[int | None] = mapped_column(ForeignKey("model_versions.id"))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    error: Mapped[str | None] = mapped_column(Text)


class Evaluation(Base):
    __tablename__ = "evaluations"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    suite: Mapped[str] = mapped_column(String(32))
    seed: Mapped[int] = mapped_column(Integer, default=0)
    agent: Mapped[str] = mapped_column(String(64))
    supervisor: Mapped[str | None] = mapped_column(String(64))
    model_version_id: Mapped[int | None] = mapped_column(ForeignKey("model_versions.id"))
    groups: Mapped[dict] = mapped_column(JSON, default=dict)
    routes: Mapped[list] = mapped_column(JSON, default=list)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    status: Mapped[str] = mapped_column(String(16), default="finished", server_default="finished")
    """One of ``EVALUATION_STATUS`` (queued by ``POST /api/evaluations``, run by the trainer
    worker)."""
    owner: Mapped[str | None] = mapped_column(String(128))
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    """The owner's last heartbeat while running (its lease: ``storage.lifecycle.LEASE_S``)."""
    spec: Mapped[dict | None] = mapped_column(JSON, default=dict)
    """What was asked: the route ids, the model spec and its resolved checkpoint."""
    error: Mapped[str | None] = mapped_column(Text)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
