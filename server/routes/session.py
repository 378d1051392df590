"""Routes of the live session: health, metrics and the teleop page; the session (state, stats,
pause / resume / reset, route and playlist); control (take over, release, re-arm, manual input,
prompts) and the control WebSocket. Input routes only *request*; the loop thread consumes."""

from __future__ import annotations

import asyncio
import json
import time
import uuid
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query, Request, WebSocket
from fastapi.responses import HTMLResponse, PlainTextResponse, Response
from pydantic import ValidationError
from starlette.websockets import WebSocketDisconnect

from server.auth import logged_in, ws_refusal
from server.dashboard import NO_STORE, login_page
from server.ratelimit import CLOSE_CODE as RATE_CLOSE
from server.ratelimit import RateLimit
from server.routes.common import (
    Auth,
    live,
    request_control,
    safe_text,
    session_out,
    unprocessable,
    validation_detail,
)
from server.schemas import ActionIn, PromptIn, SessionOut, SessionPut
from workflow.control import UNDERSTOOD, ControlEvents, HumanInput, IllegalTransition, Phase
from workflow.records import reason

PING_S = 1.0
"""The control WebSocket pings its client this often [s] (round trip: ``workflow.control``)."""
CONTROL_RATE = 120.0
"""Messages/s a control WebSocket client may send (the teleop page sends <= 60 input changes,
a heartbeat and a pong a second); beyond it they are dropped, and a flood is closed (1008)."""

ops = APIRouter(tags=["operations"])
session_r = APIRouter(prefix="/api/session", tags=["session"])
control_r = APIRouter(prefix="/api/control", tags=["control"])


@ops.get("/health")
def health(request: Request) -> dict:
    return live(request).health()


@ops.get("/teleop", response_class=HTMLResponse, include_in_schema=False)
def teleop(request: Request) -> HTMLResponse:
    """The hold-to-steer supervisor page (keydown and keyup over the control WebSocket; once a
    token is set, the dashboard's login cookie authenticates it)."""
    from importlib.resources import files

    if not logged_in(request):
        return login_page(page="/teleop")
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
    from sim.agents.base import base_policies
    from sim.road.routes import get_route

    lv = live(request)
    for r in ([body.route] if body.route else []) + (body.playlist or []):
        try:
            get_route(r)
        except KeyError:
            field = "route" if r == body.route else "playlist"
            raise unprocessable(field, f"unknown route {r!r} (hilobc routes lists them)") from None
    if body.agent is not None and body.agent not in base_policies():
        base = ", ".join(base_policies())
        raise unprocessable("agent", f"unknown agent {body.agent!r}: the car drives under a base "
                            f"agent, one of {base} (the expert is the supervisor's manual "
                            "control, and MOBC rides along as the session's model)")  # fmt: skip
    if body.model is not None:
        from server.live import StartupError

        spec = None if body.model.strip().lower() in ("none", "off", "") else body.model.strip()
        try:
            choice = lv.resolve_model(spec)  # loads and tests here, off the loop thread
        except (KeyError, StartupError, ValueError, OSError) as e:
            raise unprocessable("model", reason(e)) from None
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
    return request_control(live(request), "takeover")


@control_r.post("/release", dependencies=Auth)
def release(request: Request) -> dict:
    return request_control(live(request), "release")


@control_r.post("/rearm", dependencies=Auth)
def rearm(request: Request) -> dict:
    return request_control(live(request), "rearm")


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
        raise unprocessable("text", str(e), understood=list(UNDERSTOOD)) from None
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
                                    "a_mobc": s.a_mobc, "alert": s.alert,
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
                    request_control(lv, kind)
                elif kind == "release":
                    if not wheel.may_drive(me, phase()):
                        raise ValueError("only the supervisor holding control can release it")
                    request_control(lv, kind)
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
            except ValidationError as e:  # as REST's 422: where and why, not the input
                await ws.send_json({"type": "error", "detail": validation_detail(e.errors())})
            except (ValueError, TypeError, AttributeError) as e:
                await ws.send_json({"type": "error", "detail": safe_text(e)})
    except WebSocketDisconnect:
        pass
    finally:
        if wheel.holder == me and phase() == Phase.MANUAL:
            # The driving supervisor's connection closed: brake now, not after the timeout.
            ctl.request("deadman", "the supervisor's connection closed")
        wheel.let_go(me)
        pusher.cancel()
