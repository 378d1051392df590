"""The learned base agent: MOBC driving on its own (``--agent learned``).

Loaded by ``sim.agents.make_agent("learned", model=PATH)`` (``learned`` is in
the ``hilobc.agents`` entry points (``sim.agents.base``); the CLI does this for ``--agent learned --model PATH`` or
``--agent learned --db URL``, which uses that database's active model and checks the file
against the sha256 the registry recorded). It sees only cameras and the motion state, like a deployed
policy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sim.road.routes import BuiltRoute
from sim.world.control import Action
from sim.world.core import Observation
from trainer.checkpoint import load_checkpoint
from trainer.policy import MobcPolicy


class LearnedAgent:
    name = "learned"
    privileged = False
    needs_cameras = True

    def __init__(
        self, model: str, seed: int = 0, sha256: str | None = None, version: int | None = None
    ) -> None:
        net, self.manifest = load_checkpoint(model, expected_sha256=sha256)
        self.version = version
        self.policy = MobcPolicy(net)
        self.seed = seed
        self.last_p_to = 0.0

    def reset(self, route: BuiltRoute) -> None:
        self.policy.reset()

    def act(self, observation: Observation) -> Action:
        a, self.last_p_to, _ = self.policy.act(observation)
        return a


def learned(
    seed: int = 0, model: str | None = None, sha256: str | None = None, version: int | None = None
) -> LearnedAgent:
    """MOBC alone: a trained checkpoint drives (``--model PATH`` or the database's active)."""
    if not model:
        raise KeyError(
            "the learned agent needs a model: --model PATH, or --db URL with a pi_0 (hilobc pretrain)"
        )
    return LearnedAgent(model, seed, sha256, version)


def active_checkpoint(url: str) -> tuple[str, str, int]:
    """``(path, sha256, version id)`` of the database's active model, as the registry
    recorded them (``storage.registry``)."""
    from storage import registry
    from storage.engine import redact
    from storage.schema import open_database

    engine = open_database(url, create=False)
    try:
        rec = registry.active(engine)
    finally:
        engine.dispose()
    if rec is None:
        where = redact(url)
        raise KeyError(f"database {where} has no active model: run `hilobc pretrain --db {where}`")
    return rec.checkpoint_path, rec.sha256, rec.id


@dataclass(frozen=True)
class ModelRef:
    """A MOBC checkpoint to drive with, as ``--model`` named it."""

    path: str
    sha256: str | None = None
    """The registry's record of the file's sha256 (None for a plain path)."""
    version: int | None = None
    """The registry's version id (None for a plain path): stored on every frame it drives."""


SHIPPED_DIR = Path(__file__).parent / "models"
"""Models shipped with the project (``<name>.safetensors`` + manifest; README says how each
was made): ``--model pi0``."""


def shipped_models() -> list[str]:
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.safetensors"))


def check_version_id(spec: str) -> None:
    """Refuse a digit string that is no registry version id ("²" is a digit; ids are 64-bit)."""
    if spec.isdigit() and not (spec.isascii() and int(spec) < 2**63):
        raise KeyError(f"model {spec!r}: not a version id (a version id is a 64-bit integer)")


def resolve_model(spec: str, db: str | None = None) -> ModelRef:
    """``--model SPEC``: a checkpoint path, the name of a shipped model (``pi0``), ``active``
    (the registry's active model) or a version id (both need ``--db``). Raises ``KeyError``
    with a clear reason."""
    from storage import registry
    from storage.engine import redact
    from storage.schema import open_database

    spec = spec.strip()
    if not spec:
        raise KeyError("the model is empty: give a checkpoint path, 'active' or a version id")
    check_version_id(spec)
    if spec == "active" or spec.isdigit():
        if not db:
            raise KeyError(f"--model {spec} reads the model registry: add --db URL")
        if spec == "active":
            path, sha, version = active_checkpoint(db)
            return ModelRef(path, sha, version)
        engine = open_database(db, create=False)
        try:
            rec = registry.get(engine, int(spec))
        except registry.RegistryError as e:
            raise KeyError(
                f"{e} in {redact(db)} (GET /api/models or hilobc models list them)"
            ) from None
        finally:
            engine.dispose()
        return ModelRef(rec.checkpoint_path, rec.sha256, rec.id)
    p = Path(spec)
    if not p.with_suffix(".safetensors").is_file() and spec in shipped_models():
        return ModelRef(str(SHIPPED_DIR / f"{spec}.safetensors"))
    if not p.with_suffix(".safetensors").is_file():
        names = ", ".join(shipped_models()) or "none"
        # Worded for the CLI and the API alike (the server resolves models with its registry).
        raise KeyError(
            f"model {spec!r}: no such checkpoint (give a .safetensors path, a shipped model "
            f"({names}), 'active' or a version id of the model registry)"
        )
    return ModelRef(str(p.with_suffix(".safetensors")))


def load_policy(ref: ModelRef) -> MobcPolicy:
    """The verified checkpoint as a driving policy (for eq. 4 beside a base agent)."""
    from sim.hil.fusion import FusionConfig
    from trainer.calibration import calibration_of

    net, manifest = load_checkpoint(ref.path, expected_sha256=ref.sha256)
    fusion = FusionConfig.from_json(manifest["fusion"]) if manifest.get("fusion") else None
    return MobcPolicy(net, calibration=calibration_of(manifest), fusion=fusion)


def policy(path: str, sha256: str | None = None, version: int | None = None) -> MobcPolicy:
    """The ``mobc`` entry point of ``hilobc.policies``: a verified MOBC checkpoint as a policy."""
    return load_policy(ModelRef(path, sha256, version))
