"""Evaluations of the live server (``POST /api/evaluations``): a suite driven by a base agent,
optionally with MOBC through eq. 4, queued in the database and run by the trainer worker (a
low-priority process, never the loop's), with ``sim.hil.evaluate.evaluate`` as ``hilobc eval``
runs it.

At most :data:`MAX_OPEN` evaluations are queued or running at once (a request beyond that is
refused, :class:`EvaluationBusy`); :func:`cancel_evaluation` drops a queued one at once and
stops a running one within an episode step, as the worker's stop signal does (both through
:func:`sim.jobs.stop_requested`, which every episode polls)."""

from __future__ import annotations

import threading
from datetime import UTC, datetime

from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session, object_session

from storage import registry
from storage.engine import write_transaction
from storage.lifecycle import STOPPED_MIDWAY, queue_position
from storage.models import Evaluation, TrainingRound
from storage.schema import open_database
from workflow.records import NotFound, NothingToCancel, latest_rows, one_row, reason

MAX_OPEN = 2
"""Evaluations that may be queued or running at once (requested ones; a prevalidation does not
count)."""
PREVALIDATION = "validation"
"""The suite name of a prevalidation: the served model's validation, measured ahead of a live
round (:func:`queue_prevalidation`)."""
CANCEL_POLL_S = 0.25
"""How often a running evaluation looks for a cancel request [s]."""


class EvaluationError(ValueError):
    """A request that cannot be evaluated (with the reason); ``field`` names the argument it
    refuses (``suite``, ``agent`` or ``model``)."""

    def __init__(self, msg: str, field: str) -> None:
        super().__init__(msg)
        self.field = field


class EvaluationBusy(RuntimeError):
    """:data:`MAX_OPEN` evaluations are already queued or running."""


def queue_evaluation(
    engine: Engine, url: str, suite: str, agent: str, model: str | None, seed: int = 0
) -> int:
    """Check and queue an evaluation; its id. The model is resolved now (``active`` means the
    model active at request time), so the result names the version it measured."""
    from sim.agents import registered_agents
    from sim.hil.evaluate import resolve_suite
    from trainer.agent import check_version_id, resolve_model

    try:
        ids = resolve_suite(suite, seed)
    except KeyError as e:
        raise EvaluationError(reason(e), "suite") from None
    if not ids:
        raise EvaluationError("the suite has no routes", "suite")
    if agent not in registered_agents() or agent == "learned":
        known = ", ".join(a for a in registered_agents() if a != "learned")
        raise EvaluationError(f"unknown agent {agent!r}; use one of {known} (the model, if "
                              "given, drives beside it as MOBC)", "agent")  # fmt: skip
    ref = None
    if model is not None:
        # The server's own registry, in the API's words (the CLI's name the database URL).
        want = model.strip()
        if want == "active" and registry.active(engine) is None:
            raise EvaluationError("the server has no active model (GET /api/models)", "model")
        if want.isdigit():
            try:
                check_version_id(want)
            except KeyError as e:
                raise EvaluationError(reason(e), "model") from None
            try:
                registry.get(engine, int(want))
            except registry.RegistryError as e:
                raise EvaluationError(f"{e} (GET /api/models lists them)", "model") from None
        try:
            ref = resolve_model(model, url)
        except (KeyError, OSError) as e:
            raise EvaluationError(reason(e), "model") from None
    spec = {"routes": ids, "model": model,
            "checkpoint": None if ref is None else {"path": ref.path, "sha256": ref.sha256,
                                                    "version": ref.version}}  # fmt: skip

    def add(s):
        n = s.scalar(select(func.count(Evaluation.id)).where(
            Evaluation.status.in_(("queued", "running")),
            Evaluation.suite != PREVALIDATION))  # fmt: skip
        if n >= MAX_OPEN:
            raise EvaluationBusy(f"{n} evaluations are queued or running (at most {MAX_OPEN}): "
                                 "wait for one, or cancel it (POST /api/evaluations/{id}/cancel)")  # fmt: skip
        ev = Evaluation(suite=suite[:32], seed=seed, agent=agent, status="queued", spec=spec,
                        model_version_id=ref.version if ref else None)  # fmt: skip
        s.add(ev)
        s.flush()
        return ev.id

    return write_transaction(engine, add)


CUT_OFF_RETRIES = 2
"""How many times the served model's validation is queued again after its trainer was cut
off mid-run (killed at a stop, crashed, lease lost)."""


def queue_prevalidation(engine: Engine, live: dict) -> int | None:
    """Queue the served model's validation under a live round's settings ``live``
    (``server.live.LiveServer.live_spec``), unless it is kept already, or queued, running or
    tried before for that model: its id, or None. A round validates its candidate against the
    served model on the same routes; measured while the supervisor drives, that half of the
    round's validation is done by the time a round is asked for (issue "cockpit" 4)."""
    from workflow.rounds import cached_validation, live_rounds_config
    from workflow.scales import route_sets

    cfg = live_rounds_config("", live)
    rec = registry.active(engine)
    if rec is None:
        return None
    ids = route_sets(cfg.scale)["validate"]
    if cached_validation(rec, cfg, ids) is not None:
        return None

    def tried(conn) -> bool:
        rows = conn.execute(select(Evaluation.spec, Evaluation.status, Evaluation.error).where(
            Evaluation.suite == PREVALIDATION, Evaluation.model_version_id == rec.id))  # fmt: skip
        # Once per model and settings; again only after a trainer stopped mid-way: asked to
        # (aborted) or cut off (killed past its grace at a server's stop, crashed, lease lost),
        # and after a cut-off at most CUT_OFF_RETRIES times: a model that crashes its trainer
        # every time must not be validated in a loop.
        ends = ["cut" if st == "failed" and err in STOPPED_MIDWAY else st
                for sp, st, err in rows if (sp or {}).get("live") == live]  # fmt: skip
        done = any(x not in ("aborted", "cut") for x in ends)
        return done or ends.count("cut") > CUT_OFF_RETRIES

    with engine.connect() as c:  # a read first: the server asks every few seconds
        if tried(c):
            return None

    def add(s):
        if tried(s):
            return None
        ev = Evaluation(suite=PREVALIDATION, seed=0, agent=cfg.agent, status="queued",
                        model_version_id=rec.id,
                        spec={"kind": PREVALIDATION, "routes": ids, "model": "active",
                              "live": live})  # fmt: skip
        s.add(ev)
        s.flush()
        return ev.id

    return write_transaction(engine, add)


def _prevalidate(url: str, engine: Engine, eval_id: int, version: int, spec: dict) -> dict:
    """Run a queued prevalidation: the model's validation as a round measures it, kept in its
    registry metrics (``workflow.rounds.opt_validation``); per-route DS and IS for the row, each
    route's as it finishes (its progress on the API), all of them at the end."""
    from workflow.rounds import live_rounds_config, opt_validation

    def each(r: dict) -> None:
        _add_route(engine, eval_id, {"route": r["route"], "ds": r["ds"], "is": r["is"]})

    cfg = live_rounds_config(url, spec["live"])
    got = opt_validation(
        engine, cfg, spec["routes"], rec=registry.get(engine, version), on_row=each
    )
    routes = [
        {"route": r, "ds": ds, "is": got["routes_is"].get(r)} for r, ds in got["routes"].items()
    ]
    return {"groups": got["groups"], "routes": routes}


def cancel_evaluation(engine: Engine, eval_id: int) -> str:
    """Cancel: a queued evaluation is ``cancelled`` now; a running one is asked to stop (its
    worker records ``cancelled``). Returns the status it has now. Raises :class:`workflow.records.NotFound` (no
    such evaluation) or :class:`NothingToCancel`."""

    def cancel(s):
        ev = s.get(Evaluation, eval_id)
        if ev is None:
            raise NotFound(f"no evaluation {eval_id}")
        if ev.status == "queued":
            ev.status, ev.error = "cancelled", "cancelled on request"
            ev.finished_at = datetime.now(UTC)
        elif ev.status == "running":
            ev.spec = {**(ev.spec or {}), "cancel_requested": True}
        else:
            raise NothingToCancel(f"evaluation {eval_id} is {ev.status}: nothing to cancel")
        return ev.status

    return write_transaction(engine, cancel)


def _cancel_requested(engine: Engine, eval_id: int) -> bool:
    with engine.connect() as c:
        spec = c.execute(select(Evaluation.spec).where(Evaluation.id == eval_id)).scalar()
    return bool((spec or {}).get("cancel_requested"))


def run_queued_evaluation(url: str, eval_id: int, stop: threading.Event) -> dict | None:
    """The trainer worker's job for a claimed evaluation. ``stop`` (the worker stopping) or a
    cancel request stops it within an episode step: no scores are stored for a partial run."""
    from sim.hil.evaluate import evaluate
    from sim.jobs import stop_requested

    engine = open_database(url)
    halt, done, why = stop_requested(), threading.Event(), []

    def watch() -> None:
        while not done.wait(CANCEL_POLL_S):
            if stop.is_set() or _cancel_requested(engine, eval_id):
                why.append("stopped" if stop.is_set() else "cancelled")
                halt.set()  # every episode polls it (sim.hil.episode)
                return

    watcher = threading.Thread(target=watch, name=f"evaluation-{eval_id}-watch", daemon=True)
    watcher.start()
    try:
        status, err, out = "finished", None, None
        try:
            with engine.connect() as c:
                row = c.execute(
                    select(
                        Evaluation.agent,
                        Evaluation.seed,
                        Evaluation.spec,
                        Evaluation.model_version_id,
                    ).where(Evaluation.id == eval_id)
                ).one()
            spec = row.spec or {}
            ck = spec.get("checkpoint")
            policy = None if not ck else ("mobc", {"path": ck["path"], "sha256": ck["sha256"],
                                                   "version": ck["version"]})  # fmt: skip
            if spec.get("kind") == PREVALIDATION:
                out = _prevalidate(url, engine, eval_id, row.model_version_id, spec)
            else:
                out = evaluate(spec["routes"], row.agent, seed=row.seed, workers=1,
                               policy=policy, progress=lambda r: _add_route(engine, eval_id, r))  # fmt: skip
        except BaseException as e:  # noqa: BLE001  (recorded on the row)
            status, err = (
                ("aborted" if not isinstance(e, Exception) else "failed"),
                (f"{type(e).__name__}: {e}"[:2000]),
            )
            if not why and not isinstance(e, Exception):
                raise
        finally:
            if why:  # stopped or cancelled: a partial run is no score
                out = None
                status = "cancelled" if why[0] == "cancelled" else "aborted"
                err = "cancelled on request" if why[0] == "cancelled" else "the trainer stopped"

            def close(s):
                ev = s.get(Evaluation, eval_id)
                ev.status, ev.error, ev.finished_at = status, err, datetime.now(UTC)
                # A partial run is no score: the routes shown while it ran go with it.
                ev.groups, ev.routes = (out["groups"], out["routes"]) if out else ({}, [])

            write_transaction(engine, close)
        return out
    finally:
        done.set()
        watcher.join(2.0)
        if why == ["cancelled"]:
            halt.clear()  # this evaluation's stop, not the worker's: later jobs run
        engine.dispose()


def _add_route(engine: Engine, eval_id: int, row: dict) -> None:
    """A running evaluation's finished route, kept as it finishes (its progress on the API)."""

    def add(s):
        ev = s.get(Evaluation, eval_id)
        ev.routes = [*(ev.routes or []), row]  # a new list: JSON columns track assignment only

    write_transaction(engine, add)


def eval_out(ev: Evaluation) -> dict:
    """An evaluation as the API shows it; a queued one with its place in the queue and the job
    it waits for (a trainer runs one job at a time, rounds before evaluations); a running one
    with the routes it has finished (``routes_done`` of ``routes_total``, each route's scores in
    ``routes``), its ``groups`` once all have."""
    s = object_session(ev)
    queued = ev.status == "queued" and s is not None
    return {
        "id": ev.id, "status": ev.status, "suite": ev.suite, "seed": ev.seed, "agent": ev.agent,
        "queue_position": queue_position(s, Evaluation, ev) if queued else None,
        "waiting_for": _eval_waits_for(s, ev.id) if queued else None,
        "model_version": ev.model_version_id, "model": (ev.spec or {}).get("model"),
        "routes_done": len(ev.routes or []),
        "routes_total": len((ev.spec or {}).get("routes") or []) or None,
        "groups": ev.groups, "routes": ev.routes, "error": ev.error,
        "created_at": ev.created_at.isoformat() if ev.created_at else None,
        "finished_at": ev.finished_at.isoformat() if ev.finished_at else None,
    }  # fmt: skip


def _eval_waits_for(s: Session, eval_id: int) -> str | None:
    rnd = s.scalar(select(TrainingRound.id).where(TrainingRound.status.in_(("queued", "running")))
                   .order_by(TrainingRound.id).limit(1))  # fmt: skip
    if rnd is not None:
        return f"round {rnd} goes first: a trainer runs rounds before evaluations"
    ev = s.scalar(select(Evaluation.id).where(Evaluation.status == "running",
                                              Evaluation.id != eval_id).limit(1))  # fmt: skip
    return f"evaluation {ev} runs first: a trainer runs one job at a time" if ev else None


def list_evaluations(engine: Engine, limit: int) -> list[dict]:
    """The newest ``limit`` evaluations as the API returns them."""
    return latest_rows(engine, Evaluation, eval_out, limit)


def get_evaluation(engine: Engine, eval_id: int) -> dict:
    """One evaluation; :class:`workflow.records.NotFound` if there is none."""
    return one_row(engine, Evaluation, eval_out, eval_id, "evaluation")
