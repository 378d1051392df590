"""What every router of the live API shares: the auth dependencies, path and query types, the
live server of the request, the session as returned, control requests and safe error text."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Path, Query, Request

from server.auth import require_login, require_token
from server.schemas import SessionOut
from workflow.control import IllegalTransition

Auth = [Depends(require_token)]
Login = [Depends(require_login)]
Id = Annotated[int, Path(ge=0, le=2**31 - 1, description="a database id")]
Offset = Annotated[int, Query(ge=0, le=2**31 - 1)]


def live(request: Request):  # (server.live.LiveServer)
    return request.app.state.live


def session_out(lv) -> SessionOut:
    s = lv.loop.latest.get()
    d = {k: getattr(s, k) for k in SessionOut.model_fields if hasattr(s, k)}
    d.update(episode_id=lv.recorder.episode_id, threshold=lv.settings.threshold,
             playlist=list(lv.loop.playlist), rate_hz=lv.loop.stats.rate_hz)  # fmt: skip
    return SessionOut(**d)


def request_control(lv, event: str, detail: str | None = None) -> dict:
    try:
        mode = lv.control(event, detail)
    except IllegalTransition as e:
        raise HTTPException(409, str(e)) from None
    return {"requested": event, "mode": mode}


def safe_text(x: object, limit: int = 300) -> str:
    return str(x).encode("utf-8", "backslashreplace").decode("utf-8")[:limit]


def unprocessable(
    where: str | None, msg: str, kind: str = "value_error", **extra: object
) -> HTTPException:
    """A 422 for a value the body's schema accepts and a service refuses (an unknown route,
    model or command), in the shape of FastAPI's own: ``detail`` is a list of where and why,
    so a client reads every 422 one way. ``where`` is the body field (None: the body)."""
    loc = ["body"] if where is None else ["body", where]
    # A service's own words, whole (a prompt's lists every command understood).
    return HTTPException(422, [{"loc": loc, "msg": safe_text(msg, 2000), "type": kind, **extra}])


def validation_detail(errors: list[dict]) -> list[dict]:
    """Where and why for each of pydantic's errors, never the input echoed back (a NaN or a lone
    surrogate in it cannot be serialised, and the client sent it anyway): REST's 422 and the
    control WebSocket's error messages alike."""
    return [{"loc": [safe_text(x) for x in e.get("loc", ())], "msg": safe_text(e.get("msg")),
             "type": safe_text(e.get("type"))} for e in errors]  # fmt: skip
