"""The learned base agent: MOBC driving on its own (``--agent learned``).

Loaded by ``sim.agents.make_agent("learned", model=PATH)`` (``learned`` is in
``sim.agents.base.PLUGINS``; the CLI does this for ``--agent learned --model PATH`` or
``--agent learned --db URL``, which uses that database's active model and checks the file
against the sha256 the registry recorded). It sees only cameras and the motion state, like a deployed
policy.
"""

from __future__ import annotations

from sim.control import Action
from sim.routes import BuiltRoute
from sim.world import Observation
from trainer.checkpoint import load_checkpoint
from trainer.policy import MobcPolicy


class LearnedAgent:
    name = "learned"
    privileged = False
    needs_cameras = True

    def __init__(self, model: str, seed: int = 0, sha256: str | None = None) -> None:
        net, self.manifest = load_checkpoint(model, expected_sha256=sha256)
        self.policy = MobcPolicy(net, threads=1)
        self.seed = seed
        self.last_p_to = 0.0

    def reset(self, route: BuiltRoute) -> None:
        self.policy.reset()

    def act(self, observation: Observation) -> Action:
        a, self.last_p_to, _ = self.policy.act(observation)
        return a


def learned(seed: int = 0, model: str | None = None, sha256: str | None = None) -> LearnedAgent:
    if not model:
        raise KeyError(
            "the learned agent needs a model: --model PATH, or --db URL with a pi_0 (hilobc pretrain)"
        )
    return LearnedAgent(model, seed, sha256)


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
