"""A Bayesian candidate for benchmarks: one ``bayes`` round from the active pi_opt of a copy of
a loop database (``bench/loop_gain.py`` leaves them in results/loop/), registered as a
candidate in the copy (the original is never written)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path


def bayes_candidate(db: str, work: Path, **bayes: object) -> tuple[tuple[str, dict], str]:
    """((policy name, kwargs) for ``sim.hil.evaluate``, a description). ``bayes`` overrides
    ``trainer.bayes.BayesConfig`` fields."""
    from storage import registry
    from storage.engine import make_engine
    from storage.migrate import upgrade
    from storage.schema import open_database
    from workflow.training import run_training

    copy = work / "candidate.db"
    print(f"copying {db} -> {copy}")
    shutil.copy(db, copy)
    url = f"sqlite:///{copy}"
    upgrade(make_engine(url))  # the copy may predate the newest migrations
    t = time.monotonic()
    out = run_training(url, scale="smoke", init="active", out_dir=str(work / "models"),
                       role="candidate", mode="bayes", progress=False, trigger="request",
                       extra={"bench": "candidate"}, bayes=dict(bayes))  # fmt: skip
    engine = open_database(url)
    rec = next(r for r in registry.list_versions(engine) if r.id == out["model_version"])
    engine.dispose()
    policy = ("mobc", {"path": rec.checkpoint_path, "sha256": rec.sha256})
    return policy, f"bayes round from pi_opt of {db} ({time.monotonic() - t:.0f} s)"
