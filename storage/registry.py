"""The model registry: model versions, the one active version, promotion, roll back, lineage.

The single owner of the ``model_versions`` and ``model_activations`` tables: everything that
asks "which model is active" or changes it comes here (the CLI, training rounds, the learned
agent, later the live server).

* **Statuses** (``MODEL_STATUS``): ``candidate`` (registered by a training round, not serving),
  ``active`` (exactly one at a time), ``retired`` (served before, replaced), ``rejected``
  (refused by validation or rolled back from).
* **Activation log**: every activation (``pretrain``, ``promote``, ``activate``) appends a row;
  :func:`rollback` undoes the newest activation that is not undone yet and re-activates the
  version that was active before it. Repeated roll backs walk back through history
  (C -> B -> A), and survive restarts because the log is in the database.
* **Lineage**: each version names its parent (the model it was warm-started from), the round
  that trained it and its dataset snapshot; :func:`lineage` walks the parents.

Reads return frozen :class:`ModelRecord` values, never ORM objects bound to a session.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import Engine, select, text
from sqlalchemy.orm import Session

from storage.engine import write_transaction
from storage.models import MODEL_STATUS, ModelActivation, ModelVersion


class RegistryError(KeyError):
    """A model version that does not exist, or an operation the registry refuses."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class RejectedModel(RegistryError):
    """An activation of a ``rejected`` version without ``force``: validation refused it (or it
    was rolled back from), so serving it must be asked for explicitly."""


@dataclass(frozen=True)
class ModelRecord:
    """One model version as registered."""

    id: int
    checkpoint_path: str
    """The checkpoint's ``.safetensors`` file (its manifest sits beside it)."""
    sha256: str
    """sha256 of the weights file when it was registered; loads compare against it."""
    status: str
    """One of ``MODEL_STATUS``."""
    role: str
    """'pi0' (trained on D_Init) or 'candidate' (trained on D_EH)."""
    parent_id: int | None
    """The version it was warm-started from."""
    config: dict
    metrics: dict
    created_at: datetime


def _record(m: ModelVersion) -> ModelRecord:
    return ModelRecord(
        id=m.id,
        checkpoint_path=m.checkpoint_path,
        sha256=m.sha256,
        status=m.status,
        role=(m.config or {}).get("role", "candidate"),
        parent_id=m.parent_id,
        config=dict(m.config or {}),
        metrics=dict(m.metrics or {}),
        created_at=m.created_at,
    )


REGISTRY_LOCK = 0x48494C52  # "HILR": PostgreSQL's advisory lock key of registry changes


def lock_registry(s: Session) -> None:
    """Serialise registry writes across processes inside this write transaction: SQLite's
    ``BEGIN IMMEDIATE`` already holds the database's write lock; PostgreSQL takes a
    transaction-scoped advisory lock (released at commit)."""
    if s.get_bind().dialect.name == "postgresql":
        s.execute(text(f"SELECT pg_advisory_xact_lock({REGISTRY_LOCK})"))


def active_id_in(s: Session) -> int | None:
    """The active version's id inside an open transaction (None: the registry is empty)."""
    return s.scalars(select(ModelVersion.id).where(ModelVersion.status == "active")).first()


def register_in(
    s: Session,
    checkpoint_path: str,
    sha256: str,
    config: dict,
    role: str = "candidate",
    parent_id: int | None = None,
    metrics: dict | None = None,
) -> int:
    """Register a version inside an open write transaction (so a round can register its model
    and finish its row atomically); a ``pi0`` becomes active at once."""
    if role not in ("pi0", "candidate"):
        raise RegistryError(f"unknown model role {role!r}")
    mv = ModelVersion(
        checkpoint_path=checkpoint_path,
        sha256=sha256,
        config=dict(config) | {"role": role},
        parent_id=parent_id,
        metrics=metrics or {},
        status="candidate",
    )
    s.add(mv)
    s.flush()
    if role == "pi0":
        _activate_in(s, mv, "pretrain")
    return mv.id


def _activate_in(s: Session, mv: ModelVersion, reason: str) -> None:
    for old in s.scalars(select(ModelVersion).where(ModelVersion.status == "active")):
        if old.id != mv.id:
            old.status = "retired"
    mv.status = "active"
    s.add(ModelActivation(model_version_id=mv.id, reason=reason))


def _get_in(s: Session, version_id: int) -> ModelVersion:
    mv = s.get(ModelVersion, version_id)
    if mv is None:
        raise RegistryError(f"no model version {version_id}")
    return mv


def get(engine: Engine, version_id: int) -> ModelRecord:
    with Session(engine) as s:
        return _record(_get_in(s, version_id))


def active(engine: Engine) -> ModelRecord | None:
    """The active version, or None when nothing was trained yet."""
    with Session(engine) as s:
        mv = s.scalars(
            select(ModelVersion)
            .where(ModelVersion.status == "active")
            .order_by(ModelVersion.id.desc())
        ).first()
        return _record(mv) if mv is not None else None


def list_versions(engine: Engine) -> list[ModelRecord]:
    with Session(engine) as s:
        return [_record(m) for m in s.scalars(select(ModelVersion).order_by(ModelVersion.id))]


def promote(
    engine: Engine, version_id: int, reason: str = "promote", force: bool = False
) -> ModelRecord:
    """Make ``version_id`` the active version (the previous one is retired). A ``rejected``
    version raises :class:`RejectedModel` unless ``force``."""

    def run(s: Session) -> ModelRecord:
        mv = _get_in(s, version_id)
        if mv.status == "active":
            return _record(mv)
        if mv.status == "rejected" and not force:
            raise RejectedModel(
                f"model version {version_id} was rejected (refused by validation or rolled "
                "back from): activate it with force to serve it anyway"
            )
        _activate_in(s, mv, reason)
        s.flush()
        return _record(mv)

    return write_transaction(engine, run)


def set_status(engine: Engine, version_id: int, status: str) -> None:
    """Retire or reject a version that is not active."""
    if status not in MODEL_STATUS or status == "active":
        raise RegistryError(f"status must be one of candidate, retired, rejected; got {status!r}")

    def run(s: Session) -> None:
        mv = _get_in(s, version_id)
        if mv.status == "active":
            raise RegistryError(
                f"model version {version_id} is active: promote another or roll back first"
            )
        mv.status = status

    write_transaction(engine, run)


def update_metrics(engine: Engine, version_id: int, patch: dict) -> ModelRecord:
    """Merge ``patch`` into a version's metrics (e.g. its validation result in a loop)."""

    def run(s: Session) -> ModelRecord:
        mv = _get_in(s, version_id)
        mv.metrics = {**(mv.metrics or {}), **patch}
        s.flush()
        return _record(mv)

    return write_transaction(engine, run)


def rollback(engine: Engine) -> ModelRecord:
    """Undo the newest activation: the version active before it serves again, the undone one
    is ``rejected``. Raises :class:`RegistryError` when there is nothing to go back to."""

    def run(s: Session) -> ModelRecord:
        live = list(
            s.scalars(
                select(ModelActivation)
                .where(ModelActivation.undone.is_(False))
                .order_by(ModelActivation.id.desc())
            )
        )
        if not live:
            raise RegistryError("no model was ever activated: nothing to roll back")
        current = live[0]
        before = next((a for a in live[1:] if a.model_version_id != current.model_version_id), None)
        if before is None:
            raise RegistryError(
                f"model version {current.model_version_id} is the first one activated: "
                "there is no earlier version to roll back to"
            )
        for a in live:
            if a.model_version_id == current.model_version_id and a.id > before.id:
                a.undone = True
        cur = _get_in(s, current.model_version_id)
        prev = _get_in(s, before.model_version_id)
        cur.status = "rejected"
        prev.status = "active"
        s.flush()
        return _record(prev)

    return write_transaction(engine, run)


def lineage(engine: Engine, version_id: int) -> list[ModelRecord]:
    """``version_id`` and its ancestors (parent, grandparent, ...), newest first."""
    out: list[ModelRecord] = []
    seen: set[int] = set()
    with Session(engine) as s:
        cur: int | None = version_id
        while cur is not None and cur not in seen:
            seen.add(cur)
            mv = _get_in(s, cur)
            out.append(_record(mv))
            cur = mv.parent_id
    return out
