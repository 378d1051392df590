"""The FastAPI app of the live server: ``create_app(settings)`` with a lifespan that starts the
:class:`server.live.LiveServer` (loop thread, recorder, model watcher, trainer worker,
dashboard) and stops and joins it. Routes are thin: they validate (pydantic), call a service,
return. Input routes only *request* (``ControlEvents``, ``SessionCommands``); the loop thread
consumes.

Security (``server.auth``): once ``HILOBC_API_TOKEN`` is set, mutating routes need
``Authorization: Bearer <token>`` and the WebSockets the bearer header or the dashboard's
session cookie; foreign origins and hosts are refused; bodies over ``max_body_bytes`` get 413;
each WebSocket client has a message budget (``server.ratelimit``); CORS is off unless origins
are configured. The dashboard is served here too (``server.dashboard``).
"""

from __future__ import annotations

import asyncio
import json
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path, Query, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import (
    FileResponse,
    HTMLResponse,
    JSONResponse,
    PlainTextResponse,
    Response,
)
from pydantic import BaseModel, ConfigDict, Field, model_validator
from sqlalchemy import func, select
from starlette.websockets import WebSocketDisconnect

from server.auth import (
    LoginAttempts,
    Sessions,
    logged_in,
    require_login,
    require_token,
    ws_refusal,
)
from server.dashboard import NO_STORE, login_page
from server.dashboard import router as dashboard_r
from server.ratelimit import CLOSE_CODE as RATE_CLOSE
from server.ratelimit import RateLimit
from server.settings import Settings
from storage import registry
from storage.engine import read_session
from storage.models import VIEWS, Episode, Evaluation, Frame, SupervisionEvent, TrainingRound
from workflow.control import UNDERSTOOD, ControlEvents, HumanInput, IllegalTransition, Phase
from workflow.rounds import round_out

# -- pydantic models --------------------------------------------------------------------------


class Strict(BaseModel):
    """Request bodies: unknown fields refused, no NaN or infinity anywhere, and numbers are
    numbers (``true`` or ``"0.5"`` is not coerced into one: ``Num`` / ``Int``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @model_validator(mode="after")
    def _utf8(self) -> Strict:
        # A lone surrogate ("\ud800") is valid JSON but no text: it could not be stored,
        # logged or sent back.
        for name, v in self:
            if isinstance(v, str):
                try:
                    v.encode("utf-8")
                except UnicodeEncodeError:
                    raise ValueError(f"{name} is not valid UTF-8 text (a lone surrogate)") from None
        return self


Num = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite JSON number (an integer is a number too; a bool or a string is not)."""
Int = Annotated[int, Field(strict=True)]


class ActionIn(Strict):
    steer: Num = Field(0.0, ge=-1.0, le=1.0, description="[-1, 1], positive turns right")
    throttle: Num = Field(0.0, ge=0.0, le=1.0)
    brake: Num = Field(0.0, ge=0.0, le=1.0)
    seq: Int | None = Field(None, ge=0, le=2**62, description="echoed as input_seq once applied")


class PromptIn(Strict):
    text: str = Field(..., min_length=1, max_length=200)


class SessionPut(Strict):
    route: str | None = Field(None, max_length=64)
    agent: str | None = Field(None, max_length=32)
    model: str | None = Field(
        None, max_length=500, description="'active', a version id, a path, 'pi0' or 'none'"
    )
    playlist: list[str] | None = Field(None, min_length=1, max_length=200)


class EvaluationIn(Strict):
    suite: str = Field(..., min_length=1, max_length=2000,
                       description="smoke, full, long, short, tiny or route ids (a,b,...)")  # fmt: skip
    agent: str = Field("weak", max_length=32)
    model: str | None = Field(
        "active", max_length=500, description="'active', a version id, a path, 'pi0' or null"
    )
    seed: Int = Field(0, ge=0, le=2**31 - 1)


class RelabelIn(Strict):
    start: Int = Field(..., ge=0, le=2**31 - 1, description="first frame index of the span")
    end: Int = Field(..., ge=1, le=2**31 - 1, description="one past the span's last frame")
    reviewer: str = Field(..., min_length=1, max_length=64)
    action: tuple[Num, Num, Num] | None = Field(
        None, description="the corrective [steer, throttle, brake] for the span's frames"
    )
    command: str | None = Field(None, min_length=1, max_length=200,
                                description="the corrective command (parser text)")  # fmt: skip


class RoundIn(Strict):
    note: str | None = Field(None, max_length=200)


class SessionOut(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    tick: int
    state: str
    episode: int
    episode_id: int | None
    route: str
    agent: str
    mode: str
    frame: int
    t: float
    speed: float
    heading: float
    x: float
    y: float
    ds: float
    rc: float
    is_: float = Field(alias="is")
    T: float
    t_terms: tuple[float, float, float]
    alert: bool
    request: str | None = None
    threshold: float
    p_to: float | None
    uncertainty: float | None
    model_version: int | None
    model: str | None
    instruction: str
    a_base: tuple[float, float, float]
    a_policy: tuple[float, float, float] | None
    a_human: tuple[float, float, float] | None
    a_exec: tuple[float, float, float]
    input_seq: int
    infractions: int
    lane: int | None
    latency_ms: float | None
    speed_capped: bool
    mode_reason: str | None = None
    playlist: list[str]
    rate_hz: float


# -- auth and limits --------------------------------------------------------------------------


Auth = [Depends(require_token)]
Login = [Depends(require_login)]


class BodyLimit:
    """ASGI middleware: 413 for a body over ``limit`` bytes, declared (Content-Length) or
    streamed (chunked: read here up to the limit, then replayed to the app)."""

    def __init__(self, app, limit: int) -> None:  # noqa: ANN001
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send) -> None:  # noqa: ANN001
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for k, v in scope.get("headers", []):
            if k == b"content-length" and v.isdigit() and int(v) > self.limit:
                return await _413(send)
        chunks, seen, more = [], 0, True
        while more:
            msg = await receive()
            if msg["type"] != "http.request":
                chunks.append(msg)
                break
            seen += len(msg.get("body", b""))
            if seen > self.limit:
                return await _413(send)
            chunks.append(msg)
            more = msg.get("more_body", False)
        body = b"".join(m.get("body", b"") for m in chunks if m["type"] == "http.request")
        replay = [{"type": "http.request", "body": body, "more_body": False}]

        async def receive_again():  # noqa: ANN202
            return replay.pop() if replay else await receive()

        await self.app(scope, receive_again, send)


async def _413(send) -> None:  # noqa: ANN001
    body = b'{"detail":"request body too large"}'
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json")]})  # fmt: skip
    await send({"type": "http.response.body", "body": body})


PING_S = 1.0
"""The control WebSocket pings its client this often [s] (round trip: ``workflow.control``)."""
CONTROL_RATE = 120.0
"""Messages/s a control WebSocket client may send (the teleop page sends <= 60 input changes,
a heartbeat and a pong a second); beyond it they are dropped, and a flood is closed (1008)."""


Id = Annotated[int, Path(ge=0, le=2**31 - 1, description="a database id")]
Offset = Annotated[int, Query(ge=0, le=2**31 - 1)]

# -- helpers ------------------------------------------------------------------------------------


def live(request: Request):  # noqa: ANN201  (server.live.LiveServer)
    return request.app.state.live


def session_out(lv) -> SessionOut:  # noqa: ANN001
    s = lv.loop.latest.get()
    d = {k: getattr(s, k) for k in SessionOut.model_fields if hasattr(s, k)}
    d.update(episode_id=lv.recorder.episode_id, threshold=lv.settings.threshold,
             playlist=list(lv.loop.playlist), rate_hz=lv.loop.stats.rate_hz)  # fmt: skip
    return SessionOut(**d)


def _control(lv, event: str, detail: str | None = None) -> dict:  # noqa: ANN001
    try:
        mode = lv.control(event, detail)
    except IllegalTransition as e:
        raise HTTPException(409, str(e)) from None
    return {"requested": event, "mode": mode}


def _model_out(rec: registry.ModelRecord, active_id: int | None) -> dict:
    return {
        "id": rec.id, "status": rec.status, "role": rec.role, "parent": rec.parent_id,
        "active": rec.id == active_id, "metrics": rec.metrics,
        "created_at": rec.created_at.isoformat() if rec.created_at else None,
    }  # fmt: skip


# -- routers ------------------------------------------------------------------------------------

ops = APIRouter(tags=["operations"])
session_r = APIRouter(prefix="/api/session", tags=["session"])
control_r = APIRouter(prefix="/api/control", tags=["control"])
data_r = APIRouter(prefix="/api", tags=["data"])
train_r = APIRouter(prefix="/api", tags=["training"])


@ops.get("/health")
def health(request: Request) -> dict:
    return live(request).health()


@ops.get("/teleop", response_class=HTMLResponse, include_in_schema=False)
def teleop(request: Request) -> HTMLResponse:
    """The hold-to-steer supervisor page (keydown and keyup over the control WebSocket; once a
    token is set, the dashboard's login cookie authenticates it)."""
    from importlib.resources import files

    if not logged_in(request):
        return login_page()
    return HTMLResponse(files("webui").joinpath("teleop.html").read_text(), headers=NO_STORE)


@ops.get("/metrics", response_class=PlainTextResponse)
def metrics(request: Request) -> Response:
    from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

    return Response(generate_latest(request.app.state.metrics.registry),
                    media_type=CONTENT_TYPE_LATEST)  # fmt: skip


@session_r.get("", response_model=SessionOut, response_model_by_alias=True)
def get_session(request: Request) -> SessionOut:
    return session_out(live(request))


@session_r.get("/stats")
def session_stats(
    request: Request, last: Annotated[int | None, Query(ge=1, le=20000)] = None
) -> dict:
    """Loop counters; tick percentiles over the recent ticks (the ``last`` ones)."""
    st = live(request).loop.stats
    return {"ticks": st.ticks, "steps": st.steps, "overruns": st.overruns,
            "rate_hz": st.rate_hz, "tick": st.percentiles(last), "swaps": st.swaps,
            "deadman_stops": st.deadman_stops, "illegal_requests": st.illegal_requests,
            "intervention_frames": st.intervention_frames,
            "recorder_depth": live(request).recorder.depth, "overrun_log": list(st.slow)}  # fmt: skip


@session_r.post("/{action}", dependencies=Auth)
def session_action(request: Request, action: Literal["pause", "resume", "reset"]) -> dict:
    live(request).loop.commands.request(action)
    return {"requested": action}


@session_r.put("", dependencies=Auth)
def put_session(request: Request, body: SessionPut) -> dict:
    from sim.agents import registered_agents
    from sim.road.routes import get_route

    lv = live(request)
    for r in ([body.route] if body.route else []) + (body.playlist or []):
        try:
            get_route(r)
        except KeyError:
            raise HTTPException(422, f"unknown route {r!r} (hilobc routes lists them)") from None
    if body.agent is not None and (
        body.agent not in registered_agents() or body.agent in ("learned", "expert")
    ):
        raise HTTPException(422, "agent must be one of random, greedy, weak, medium, strong")
    if body.model is not None:
        from server.live import StartupError

        spec = None if body.model.strip().lower() in ("none", "off", "") else body.model.strip()
        try:
            choice = lv.resolve_model(spec)  # loads and tests here, off the loop thread
        except (KeyError, StartupError, ValueError, OSError) as e:
            raise HTTPException(422, str(e).strip("'\"")) from None
        lv.mailbox.pin()  # an in-flight registry offer is void from here
        lv.watcher.follow = choice.follow
        lv.loop.commands.request("model", model=choice.model)
        if choice.follow:
            lv.watcher.poke()
    if body.route or body.agent or body.playlist:
        lv.loop.commands.request(
            "configure", route=body.route, agent=body.agent, playlist=body.playlist
        )
    return {"requested": body.model_dump(exclude_none=True)}


@control_r.post("/takeover", dependencies=Auth)
def takeover(request: Request) -> dict:
    return _control(live(request), "takeover")


@control_r.post("/release", dependencies=Auth)
def release(request: Request) -> dict:
    return _control(live(request), "release")


@control_r.post("/rearm", dependencies=Auth)
def rearm(request: Request) -> dict:
    return _control(live(request), "rearm")


@control_r.post("/action", dependencies=Auth)
def action(request: Request, body: ActionIn) -> dict:
    lv = live(request)
    phase = Phase(lv.loop.latest.get().mode)
    if phase == Phase.DEADMAN:
        raise HTTPException(
            409, "the deadman stopped the car: re-arm first (POST /api/control/rearm)"
        )
    lv.controls.set_input(HumanInput(body.steer, body.throttle, body.brake), body.seq)
    return {"accepted": True, "mode": phase.value,
            "note": None if phase == Phase.MANUAL else "input is applied in manual mode"}  # fmt: skip


@control_r.post("/prompt", dependencies=Auth)
def prompt(request: Request, body: PromptIn) -> dict:
    from workflow.control import UnknownCommand

    lv = live(request)
    try:
        cmd = lv.prompt(body.text)
    except UnknownCommand as e:
        raise HTTPException(422, {"error": str(e), "understood": list(UNDERSTOOD)}) from None
    except IllegalTransition as e:
        raise HTTPException(409, str(e)) from None
    return {"requested": "prompt", "mode": lv.loop.latest.get().mode, "command": cmd}


@control_r.websocket("/ws")
async def control_ws(ws: WebSocket) -> None:
    """Input at >= 50 Hz. Client messages (JSON): ``{"type": "input", "steer", "throttle",
    "brake", "seq"}`` (the full state, on every change), ``{"type": "heartbeat"}``,
    ``{"type": "takeover" | "release" | "rearm"}``, ``{"type": "request_control"}``. The
    server sends ``{"type": "state", ...}`` (mode, frame, input_seq applied, speed, ``wheel``:
    'you' | 'other' | null, ``control_requested``) each frame and ``{"type": "error",
    "detail"}``. One wheel (``workflow.control.Wheel``): the client that takes over holds
    control; others observe until it releases or goes away. A silent holder in manual mode
    trips the deadman like any other; a holder whose connection closes in manual mode trips
    it at once. The server also sends ``{"type": "ping", "ts"}`` every second: answer
    ``{"type": "pong", "ts"}`` (the latency estimate, ``workflow.control``)."""
    refusal = ws_refusal(ws)
    # Accept, then close with the code: closed before the handshake, a browser sees only an
    # HTTP 403 (close code 1006) and the page could not say why. Nothing is read or sent first.
    await ws.accept()
    if refusal is not None:
        await ws.close(code=refusal[0], reason=refusal[1])
        return
    lv = ws.app.state.live
    ctl: ControlEvents = lv.controls
    wheel = lv.wheel
    me = uuid.uuid4().hex

    def phase() -> Phase:
        return Phase(lv.loop.latest.get().mode)

    async def push() -> None:
        tick, pinged = -1, 0.0
        while True:
            now = time.monotonic()
            if now - pinged >= PING_S:  # the round trip, for the latency estimate
                pinged = now
                await ws.send_json({"type": "ping", "ts": now})
            s = await asyncio.to_thread(lv.loop.latest.wait_newer, tick, 0.5)
            if s.tick != tick:
                tick = s.tick
                h = wheel.holder
                await ws.send_json({"type": "state", "mode": s.mode, "frame": s.frame,
                                    "input_seq": s.input_seq, "speed": s.speed,
                                    "a_exec": s.a_exec, "a_base": s.a_base,
                                    "a_policy": s.a_policy, "alert": s.alert,
                                    "wheel": None if h is None else ("you" if h == me else "other"),
                                    "control_requested": h == me
                                    and wheel.requested_by is not None,
                                    "latency_ms": s.latency_ms,
                                    "speed_capped": s.speed_capped,
                                    "reason": s.mode_reason})  # fmt: skip

    pusher = asyncio.create_task(push())
    limit, told = RateLimit(CONTROL_RATE, CONTROL_RATE), -1.0
    try:
        while True:
            got = await ws.receive()
            if got["type"] == "websocket.disconnect":
                raise WebSocketDisconnect(got.get("code", 1000))
            if not limit.take():  # dropped unread: a flood costs a receive, nothing more
                if limit.abusive:
                    await ws.close(code=RATE_CLOSE, reason=limit.reason())
                    break
                if time.monotonic() - told >= 1.0:
                    told = time.monotonic()
                    await ws.send_json({"type": "error", "detail": f"dropped: {limit.reason()}"})
                continue
            raw = got.get("text")
            if raw is None:  # a binary frame: the protocol is JSON text
                await ws.send_json({"type": "error", "detail": "binary frames are not accepted: "
                                    "send JSON text"})  # fmt: skip
                continue
            if len(raw) > 4096:
                await ws.send_json({"type": "error", "detail": "message too large"})
                continue
            try:
                msg = json.loads(raw)
                kind = msg.get("type")
                if kind == "heartbeat":
                    if wheel.may_drive(me, phase()):  # an observer's presence is not the holder's
                        ctl.heartbeat()
                elif kind == "input":
                    a = ActionIn(**{k: msg[k] for k in ("steer", "throttle", "brake", "seq")
                                    if k in msg})  # fmt: skip
                    if not wheel.may_drive(me, phase()):
                        raise ValueError("another supervisor holds control: you observe "
                                         "(send request_control)")  # fmt: skip
                    if phase() == Phase.DEADMAN:
                        ctl.heartbeat()  # present, but the car stays stopped until re-armed
                        continue
                    ctl.set_input(HumanInput(a.steer, a.throttle, a.brake), a.seq)
                elif kind in ("takeover", "rearm"):
                    if not wheel.claim(me, phase()):
                        raise ValueError("another supervisor holds control: you observe "
                                         "(send request_control)")  # fmt: skip
                    _control(lv, kind)
                elif kind == "release":
                    if not wheel.may_drive(me, phase()):
                        raise ValueError("only the supervisor holding control can release it")
                    _control(lv, kind)
                    wheel.let_go(me)
                elif kind == "request_control":
                    wheel.ask(me)
                elif kind == "pong":
                    if wheel.holder in (None, me):  # the driving client's link counts
                        ctl.report_rtt(time.monotonic() - float(msg.get("ts")))  # bad ts: TypeError
                else:
                    raise ValueError(f"unknown message type {kind!r}")
            except HTTPException as e:
                await ws.send_json({"type": "error", "detail": e.detail})
            except RecursionError:  # JSON nested too deep for the parser
                await ws.send_json({"type": "error", "detail": "message nested too deeply"})
            except (ValueError, TypeError, AttributeError) as e:
                await ws.send_json({"type": "error", "detail": _safe_text(e)})
    except WebSocketDisconnect:
        pass
    finally:
        if wheel.holder == me and phase() == Phase.MANUAL:
            # The driving supervisor's connection closed: brake now, not after the timeout.
            ctl.request("deadman", "the supervisor's connection closed")
        wheel.let_go(me)
        pusher.cancel()


@data_r.get("/episodes")
def episodes(
    request: Request,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Offset = 0,
) -> dict:
    eng = live(request).engine
    with read_session(eng) as c:
        total = c.execute(select(func.count()).select_from(Episode)).scalar_one()
        rows = c.scalars(select(Episode).order_by(Episode.id.desc()).limit(limit)
                         .offset(offset)).all()  # fmt: skip
    cols = ("id", "route", "agent", "supervisor", "station", "mode", "status", "seed",
            "model_version_id", "ds", "rc", "failure")  # fmt: skip
    return {"total": total, "episodes": [
        {**{k: getattr(r, k) for k in cols}, "is": r.is_,
         "started_at": r.started_at.isoformat() if r.started_at else None} for r in rows]}  # fmt: skip


@data_r.get("/episodes/{episode_id}")
def episode(
    request: Request,
    episode_id: Id,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Offset = 0,
) -> dict:
    eng = live(request).engine
    cols = (Frame.index, Frame.time, Frame.intervention, Frame.prompt, Frame.instruction,
            Frame.a_base, Frame.a_human, Frame.a_exec, Frame.a_mobc, Frame.p_to, Frame.t_value,
            Frame.model_version_id, Frame.motion)  # fmt: skip
    with read_session(eng) as c:
        ep = c.get(Episode, episode_id)
        if ep is None:
            raise HTTPException(404, f"no episode {episode_id}")
        n = c.execute(select(func.count()).select_from(Frame)
                      .where(Frame.episode_id == episode_id)).scalar_one()  # fmt: skip
        frames = c.execute(select(*cols).where(Frame.episode_id == episode_id)
                           .order_by(Frame.index).limit(limit).offset(offset)).all()  # fmt: skip
        events = c.scalars(select(SupervisionEvent).where(
            SupervisionEvent.episode_id == episode_id).order_by(SupervisionEvent.id)).all()  # fmt: skip
    out = {k: getattr(ep, k) for k in ("id", "route", "agent", "supervisor", "station", "mode", "status",
                                        "seed", "model_version_id", "ds", "rc", "failure",
                                        "infractions")}  # fmt: skip
    out["is"] = ep.is_
    out["frames_total"] = n
    out["frames"] = [dict(f._mapping) for f in frames]
    out["events"] = [{k: getattr(e, k) for k in ("frame", "time", "event", "src", "dst",
                                                  "detail")} for e in events]  # fmt: skip
    return out


@data_r.post("/episodes/{episode_id}/relabels", status_code=201, dependencies=Auth)
def add_relabel(request: Request, episode_id: Id, body: RelabelIn) -> dict:
    """Mark a recorded span as "should have intervened"; its uncorrected frames enter D_IA as
    type ``relabel`` with the reviewer's name."""
    from workflow.review import NotFound, relabel

    try:
        return relabel(live(request).engine, episode_id, body.start, body.end, body.reviewer,
                       body.action, body.command)  # fmt: skip
    except NotFound as e:
        raise HTTPException(404, str(e)) from None
    except ValueError as e:  # ReviewError, UnknownCommand, a bad action channel
        raise HTTPException(422, str(e)) from None


@data_r.get("/episodes/{episode_id}/relabels")
def list_relabels(request: Request, episode_id: Id) -> dict:
    from workflow.review import relabels

    return {"relabels": relabels(live(request).engine, episode_id)}


@data_r.get("/episodes/{episode_id}/frames/{index}/views/{view}.jpg",
            response_class=Response, responses={200: {"content": {"image/jpeg": {}}}})  # fmt: skip
def frame_view(request: Request, episode_id: Id, index: Id, view: Literal[VIEWS]) -> Response:  # type: ignore[valid-type]
    col = getattr(Frame, f"img_{view}")
    with live(request).engine.connect() as c:
        row = c.execute(
            select(col).where(Frame.episode_id == episode_id, Frame.index == index)
        ).first()
    if row is None:
        raise HTTPException(404, f"no frame {index} in episode {episode_id}")
    if row[0] is None:
        raise HTTPException(404, f"frame {index} of episode {episode_id} has no {view} view")
    return Response(bytes(row[0]), media_type="image/jpeg")


@data_r.get("/episodes/{episode_id}/video.mp4", response_class=FileResponse, dependencies=Login,
            responses={200: {"content": {"video/mp4": {}}}})  # fmt: skip
def episode_video_file(request: Request, episode_id: Id) -> FileResponse:
    """The recorded episode as an H.264 video (``workflow.videos``): its views, the bird's-eye
    view and the HUD. Rendered on request, one at a time (409 while another renders); with a
    token configured it needs the token or a dashboard login (it takes the CPU for seconds)."""
    from workflow.videos import VideoBusy, VideoError

    try:
        path = live(request).videos.render(live(request).engine, episode_id)
    except VideoBusy as e:
        raise HTTPException(409, str(e)) from None
    except VideoError as e:
        raise HTTPException(404, str(e)) from None
    return FileResponse(path, media_type="video/mp4", filename=f"episode-{episode_id}.mp4")


@data_r.get("/dataset/export", response_class=FileResponse, dependencies=Auth,
            responses={200: {"content": {"application/vnd.apache.parquet": {}}}})  # fmt: skip
def dataset_export(
    request: Request,
    table: Literal["frames", "episodes"] = "frames",
    images: Annotated[bool, Query(description="include the three JPEG columns")] = True,
) -> FileResponse:
    """One table as Parquet (``storage.export``), written in a child process at a lower
    priority, one export at a time, and served again while the database has not changed
    (``workflow.exports``); 409 while another export is being written."""
    from storage.export import ExportError
    from workflow.exports import ExportBusy

    try:
        path = request.app.state.exports.get(table, images)
    except ExportBusy as e:
        raise HTTPException(409, str(e), headers={"Retry-After": "10"}) from None
    except ExportError as e:
        raise HTTPException(503, str(e)) from None
    return FileResponse(path, filename=f"{table}.parquet",
                        media_type="application/vnd.apache.parquet")  # fmt: skip


@train_r.post("/training/rounds", status_code=202, dependencies=Auth)
def start_round(request: Request, body: RoundIn | None = None) -> dict:
    from workflow.rounds import RoundBusy

    lv = live(request)
    try:
        rid = lv.request_round("request")
    except RoundBusy as e:
        raise HTTPException(409, str(e)) from None
    return {"id": rid, "status": "queued",
            "trainer": lv.settings.trainer_mode}  # fmt: skip


def _latest(request: Request, table: type, out, limit: int) -> list[dict]:  # noqa: ANN001
    with read_session(live(request).engine) as c:
        return [out(r) for r in c.scalars(select(table).order_by(table.id.desc()).limit(limit))]


def _one(request: Request, table: type, out, row_id: int, what: str) -> dict:  # noqa: ANN001
    with read_session(live(request).engine) as c:
        r = c.get(table, row_id)
        if r is None:
            raise HTTPException(404, f"no {what} {row_id}")
        return out(r)


@train_r.get("/training/rounds")
def list_rounds(request: Request, limit: Annotated[int, Query(ge=1, le=500)] = 50) -> dict:
    return {"rounds": _latest(request, TrainingRound, round_out, limit)}


@train_r.get("/training/rounds/{round_id}")
def get_round(request: Request, round_id: Id) -> dict:
    return _one(request, TrainingRound, round_out, round_id, "training round")


@train_r.post("/training/rounds/{round_id}/cancel", dependencies=Auth)
def cancel_round(request: Request, round_id: Id) -> dict:
    from storage.engine import write_transaction

    def cancel(s):  # noqa: ANN001, ANN202
        r = s.get(TrainingRound, round_id)
        if r is None:
            raise HTTPException(404, f"no training round {round_id}")
        if r.status == "queued":
            r.status, r.error = "cancelled", "cancelled on request"
        elif r.status == "running":
            r.metrics = {**(r.metrics or {}), "cancel_requested": True}
        else:
            raise HTTPException(409, f"round {round_id} is {r.status}: nothing to cancel")
        return r.status

    status = write_transaction(live(request).engine, cancel)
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
        raise HTTPException(422, str(e)) from None
    except EvaluationBusy as e:
        raise HTTPException(409, str(e)) from None
    return {"id": eid, "status": "queued", "trainer": lv.settings.trainer_mode}


@train_r.post("/evaluations/{eval_id}/cancel", dependencies=Auth)
def cancel_evaluation(request: Request, eval_id: Id) -> dict:
    """A queued evaluation is cancelled at once; a running one stops within an episode step
    (its worker records ``cancelled``, with no scores)."""
    from workflow.evaluations import NothingToCancel
    from workflow.evaluations import cancel_evaluation as cancel

    try:
        status = cancel(live(request).engine, eval_id)
    except LookupError as e:
        raise HTTPException(404, str(e)) from None
    except NothingToCancel as e:
        raise HTTPException(409, str(e)) from None
    return {"id": eval_id, "status": status,
            "note": "stops within an episode step" if status == "running" else None}  # fmt: skip


def _eval_out(ev: Evaluation) -> dict:
    return {
        "id": ev.id, "status": ev.status, "suite": ev.suite, "seed": ev.seed, "agent": ev.agent,
        "model_version": ev.model_version_id, "model": (ev.spec or {}).get("model"),
        "groups": ev.groups, "routes": ev.routes, "error": ev.error,
        "created_at": ev.created_at.isoformat() if ev.created_at else None,
        "finished_at": ev.finished_at.isoformat() if ev.finished_at else None,
    }  # fmt: skip


@train_r.get("/evaluations")
def list_evaluations(request: Request, limit: Annotated[int, Query(ge=1, le=500)] = 50) -> dict:
    return {"evaluations": _latest(request, Evaluation, _eval_out, limit)}


@train_r.get("/evaluations/{eval_id}")
def get_evaluation(request: Request, eval_id: Id) -> dict:
    return _one(request, Evaluation, _eval_out, eval_id, "evaluation")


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
        raise HTTPException(409, str(e).strip("'\"")) from None
    except registry.RegistryError as e:
        raise HTTPException(404, str(e).strip("'\"")) from None


@train_r.post("/models/rollback", dependencies=Auth)
def rollback(request: Request) -> dict:
    try:
        return {"active": live(request).rollback()}
    except registry.RegistryError as e:
        raise HTTPException(409, str(e).strip("'\"")) from None


# -- the app ------------------------------------------------------------------------------------


def _safe_text(x: object) -> str:
    return str(x).encode("utf-8", "backslashreplace").decode("utf-8")[:300]


async def _invalid_request(_request: Request, exc: Exception) -> JSONResponse:
    """422 with where and why for each error. Never the input echoed back: a NaN or a lone
    surrogate in it cannot be serialised (that was a 500), and the client sent it anyway."""
    errors = getattr(exc, "errors", lambda: [])()
    detail = [{"loc": [_safe_text(x) for x in e.get("loc", ())], "msg": _safe_text(e.get("msg")),
               "type": _safe_text(e.get("type"))} for e in errors]  # fmt: skip
    return JSONResponse({"detail": detail}, status_code=422)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app; nothing starts until its lifespan runs (uvicorn, or a TestClient)."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from server.live import LiveServer
        from server.metrics import LiveMetrics
        from workflow.exports import Exports

        lv = LiveServer(settings)
        app.state.live = lv
        app.state.exports = Exports(settings.db_url, lv.engine)
        app.state.metrics = LiveMetrics(lv)
        lv.loop.on_tick = app.state.metrics.on_tick
        try:
            lv.start()
            yield
        finally:
            await asyncio.to_thread(lv.stop)
            app.state.exports.close()

    app = FastAPI(
        title="HiL-OBC Lab",
        summary="Human-in-the-loop online behaviour cloning: live supervision server",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.sessions = Sessions()
    app.state.login_attempts = LoginAttempts()
    app.add_exception_handler(RequestValidationError, _invalid_request)
    from server.cockpit import ViewEncoder
    from server.cockpit import router as cockpit_r

    app.state.view_encoder = ViewEncoder()
    for r in (ops, session_r, control_r, data_r, train_r, dashboard_r, cockpit_r):
        app.include_router(r)
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["*"], allow_headers=["*"])  # fmt: skip
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    from starlette.middleware.trustedhost import TrustedHostMiddleware

    # Outermost: DNS rebinding (a foreign name resolving to 127.0.0.1 makes its pages
    # same-origin with it) ends here, before any route or socket (400, "Invalid host header").
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=allowed_hosts(settings))
    return app


def allowed_hosts(settings: Settings) -> list[str]:
    """Loopback, the bound address (unless a wildcard) and ``HILOBC_ALLOWED_HOSTS``."""
    hosts = ["127.0.0.1", "localhost", "::1", "[::1]", *settings.allowed_hosts]
    if settings.host not in ("0.0.0.0", "::", ""):
        hosts.append(settings.host)
    return hosts
