"""Models by name: one resolver that turns a model spec into a verified registry record.

A spec is a checkpoint path, the name of a shipped model (``pi0``, ``weak-opt``, ...),
``active`` or a version id. :func:`register_model` verifies the checkpoint (its manifest's
sha256 against the file) and registers it once: into an empty registry as pi_0 (active at once),
otherwise as a candidate that ``hilobc models activate`` can serve. ``hilobc models register``,
``hilobc train --init SPEC``, ``hilobc rounds --init-model`` and the live server on a fresh
database all go through it."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from storage import registry
from storage.engine import write_transaction
from storage.models import ModelVersion
from workflow.records import reason


class ModelSpecError(KeyError):
    """The spec names no model, or its checkpoint does not verify; the message says why."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class Registered:
    """A model spec as a registry record."""

    record: registry.ModelRecord
    new: bool
    """Whether this call registered it (False: the spec named a record, or the same file
    with the same sha256 was registered before)."""


def register_model(engine: Engine, spec: str, db_url: str | None = None) -> Registered:
    """The registry record of ``spec``, registering a checkpoint file on first use (see the
    module docstring). Raises :class:`ModelSpecError`."""
    from trainer.agent import resolve_model
    from trainer.checkpoint import CheckpointError, load_checkpoint

    spec = (spec or "").strip()
    if spec == "active" or spec.isdigit():
        if spec == "active":
            rec = registry.active(engine)
            if rec is None:
                raise ModelSpecError("the registry has no active model yet (hilobc models "
                                     "register pi0, or hilobc pretrain)")  # fmt: skip
            return Registered(rec, False)
        try:
            return Registered(registry.get(engine, int(spec)), False)
        except registry.RegistryError as e:
            raise ModelSpecError(reason(e)) from None
    try:
        ref = resolve_model(spec, db_url)
    except KeyError as e:
        raise ModelSpecError(
            str(e.args[0] if e.args else spec).replace("--model ", "", 1)
        ) from None
    try:
        net, manifest = load_checkpoint(ref.path, expected_sha256=ref.sha256)
    except CheckpointError as e:
        raise ModelSpecError(f"{spec}: {e}") from None
    sha = manifest["sha256"]

    def reg(s: Session) -> tuple[int, bool]:
        # Stations starting together on one fresh database register it once: the first takes
        # the lock and registers, the others find it.
        registry.lock_registry(s)
        same = s.scalars(select(ModelVersion.id).where(ModelVersion.sha256 == sha,
                         ModelVersion.checkpoint_path == ref.path)).first()  # fmt: skip
        if same is not None:
            return same, False
        role = "pi0" if registry.active_id_in(s) is None else "candidate"
        vid = registry.register_in(s, ref.path, sha, net.cfg.to_dict(), role=role,
                                   metrics={"imported": spec})  # fmt: skip
        return vid, True

    vid, new = write_transaction(engine, reg)
    return Registered(registry.get(engine, vid), new)
