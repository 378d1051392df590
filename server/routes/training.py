"""Routes of training: rounds (request, list, cancel), evaluations and the model registry
(list, activate, roll back)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request

from server.routes.common import Auth, Id, live, unprocessable
from server.schemas import EvaluationIn, RoundIn
from storage import registry
from workflow import evaluations, round_queue
from workflow.records import reason
from workflow.round_queue import RoundBusy


def _model_out(rec: registry.ModelRecord, active_id: int | None) -> dict:
    return {
        "id": rec.id, "status": rec.status, "role": rec.role, "parent": rec.parent_id,
        "active": rec.id == active_id, "metrics": rec.metrics,
        "created_at": rec.created_at.isoformat() if rec.created_at else None,
    }  # fmt: skip


train_r = APIRouter(prefix="/api", tags=["training"])


@train_r.post("/training/rounds", status_code=202, dependencies=Auth)
def start_round(request: Request, body: RoundIn | None = None) -> dict:
    lv = live(request)
    try:
        rid = lv.request_round("request", body.note if body is not None else None)
    except RoundBusy as e:
        raise HTTPException(409, str(e)) from None
    return {"id": rid, "status": "queued",
            "trainer": lv.settings.trainer_mode}  # fmt: skip


@train_r.get("/training/rounds")
def list_rounds(request: Request, limit: Annotated[int, Query(ge=1, le=500)] = 50) -> dict:
    return {"rounds": round_queue.list_rounds(live(request).engine, limit)}


@train_r.get("/training/rounds/{round_id}")
def get_round(request: Request, round_id: Id) -> dict:
    return round_queue.get_round(live(request).engine, round_id)


@train_r.post("/training/rounds/{round_id}/cancel", dependencies=Auth)
def cancel_round(request: Request, round_id: Id) -> dict:
    status = round_queue.cancel_round(live(request).engine, round_id)
    return {"id": round_id, "status": status,
            "note": "stops at the next batch" if status == "running" else None}  # fmt: skip


@train_r.post("/evaluations", status_code=202, dependencies=Auth)
def start_evaluation(request: Request, body: EvaluationIn) -> dict:
    """Queue a suite for the trainer worker's process (never the loop's)."""
    from workflow.evaluations import EvaluationBusy, EvaluationError, queue_evaluation

    lv = live(request)
    try:
        eid = queue_evaluation(lv.engine, lv.settings.db_url, body.suite, body.agent,
                               body.model, body.seed)  # fmt: skip
    except EvaluationError as e:
        raise unprocessable(e.field, str(e)) from None
    except EvaluationBusy as e:
        raise HTTPException(409, str(e)) from None
    return {"id": eid, "status": "queued", "trainer": lv.settings.trainer_mode}


@train_r.post("/evaluations/{eval_id}/cancel", dependencies=Auth)
def cancel_evaluation(request: Request, eval_id: Id) -> dict:
    """A queued evaluation is cancelled at once; a running one stops within an episode step
    (its worker records ``cancelled``, with no scores)."""
    from workflow.evaluations import cancel_evaluation as cancel

    status = cancel(live(request).engine, eval_id)
    return {"id": eval_id, "status": status,
            "note": "stops within an episode step" if status == "running" else None}  # fmt: skip


@train_r.get("/evaluations")
def list_evaluations(request: Request, limit: Annotated[int, Query(ge=1, le=500)] = 50) -> dict:
    return {"evaluations": evaluations.list_evaluations(live(request).engine, limit)}


@train_r.get("/evaluations/{eval_id}")
def get_evaluation(request: Request, eval_id: Id) -> dict:
    return evaluations.get_evaluation(live(request).engine, eval_id)


@train_r.get("/models")
def models(request: Request) -> dict:
    eng = live(request).engine
    act = registry.active(eng)
    aid = act.id if act else None
    return {"active": aid, "serving": live(request).loop.served_version(),
            "models": [_model_out(m, aid) for m in registry.list_versions(eng)]}  # fmt: skip


@train_r.post("/models/{version_id}/activate", dependencies=Auth)
def activate(
    request: Request,
    version_id: Id,
    force: Annotated[bool, Query(description="serve a rejected version anyway")] = False,
) -> dict:
    try:
        return {"active": live(request).activate(version_id, force=force)}
    except registry.RejectedModel as e:
        raise HTTPException(409, reason(e)) from None
    except registry.RegistryError as e:
        raise HTTPException(404, reason(e)) from None


@train_r.post("/models/rollback", dependencies=Auth)
def rollback(request: Request) -> dict:
    try:
        return {"active": live(request).rollback()}
    except registry.RegistryError as e:
        raise HTTPException(409, reason(e)) from None
