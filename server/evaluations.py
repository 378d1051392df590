"""Evaluations of the live server (``POST /api/evaluations``): a suite driven by a base agent,
optionally with MOBC through eq. 4, queued in the database and run by the trainer worker (a
low-priority process, never the loop's), with ``sim.hil.evaluate.evaluate`` as ``hilobc eval``
runs it."""

from __future__ import annotations

import threading
from datetime import UTC, datetime

from sqlalchemy import Engine, select

from storage.engine import write_transaction
from storage.models import Evaluation
from storage.schema import open_database


class EvaluationError(ValueError):
    """A request that cannot be evaluated (with the reason)."""


def queue_evaluation(
    engine: Engine, url: str, suite: str, agent: str, model: str | None, seed: int = 0
) -> int:
    """Check and queue an evaluation; its id. The model is resolved now (``active`` means the
    model active at request time), so the result names the version it measured."""
    from sim.agents import registered_agents
    from sim.hil.evaluate import resolve_suite
    from trainer.agent import resolve_model

    try:
        ids = resolve_suite(suite, seed)
    except KeyError as e:
        raise EvaluationError(str(e).strip("'\"")) from None
    if not ids:
        raise EvaluationError("the suite has no routes")
    if agent not in registered_agents() or agent == "learned":
        raise EvaluationError(f"unknown agent {agent!r}; use one of random, greedy, weak, "
                              "medium, strong, expert")  # fmt: skip
    ref = None
    if model is not None:
        try:
            ref = resolve_model(model, url)
        except (KeyError, OSError) as e:
            raise EvaluationError(str(e).strip("'\"")) from None
    spec = {"routes": ids, "model": model,
            "checkpoint": None if ref is None else {"path": ref.path, "sha256": ref.sha256,
                                                    "version": ref.version}}  # fmt: skip

    def add(s):  # noqa: ANN001, ANN202
        ev = Evaluation(suite=suite[:32], seed=seed, agent=agent, status="queued", spec=spec,
                        model_version_id=ref.version if ref else None)  # fmt: skip
        s.add(ev)
        s.flush()
        return ev.id

    return write_transaction(engine, add)


def run_queued_evaluation(url: str, eval_id: int, stop: threading.Event) -> dict | None:
    """The trainer worker's job for a claimed evaluation."""
    from sim.hil.evaluate import evaluate

    engine = open_database(url)
    try:
        status, err, out = "finished", None, None
        try:
            with engine.connect() as c:
                row = c.execute(
                    select(Evaluation.agent, Evaluation.seed, Evaluation.spec).where(
                        Evaluation.id == eval_id
                    )
                ).one()
            spec = row.spec or {}
            ck = spec.get("checkpoint")
            policy = None if not ck else ("mobc", {"path": ck["path"], "sha256": ck["sha256"],
                                                   "version": ck["version"]})  # fmt: skip
            out = evaluate(spec["routes"], row.agent, seed=row.seed, workers=1, policy=policy)
        except BaseException as e:  # noqa: BLE001  (recorded on the row)
            status, err = (
                ("aborted" if not isinstance(e, Exception) else "failed"),
                (f"{type(e).__name__}: {e}"[:2000]),
            )
            if not isinstance(e, Exception):
                raise
        finally:

            def close(s):  # noqa: ANN001, ANN202
                ev = s.get(Evaluation, eval_id)
                ev.status, ev.error, ev.finished_at = status, err, datetime.now(UTC)
                if out is not None:
                    ev.groups, ev.routes = out["groups"], out["routes"]

            write_transaction(engine, close)
        return out
    finally:
        engine.dispose()
