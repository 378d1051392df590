"""The live session's latest frame as every face reads it: the dashboard, the cockpit,
``GET /api/session`` and the WebSockets. The loop thread publishes one per tick (latest wins,
``server.loop.LatestSlot``); readers never wait on the loop."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Snapshot:
    """The latest frame as the dashboard and ``GET /api/session`` see it."""

    tick: int
    """Loop ticks so far (running or not)."""
    state: str
    """'running' | 'paused' | 'loading'."""
    episode: int
    """Episodes started by this server (0-based)."""
    route: str
    agent: str
    mode: str
    """The supervision phase (``workflow.control.Phase``)."""
    frame: int = 0
    t: float = 0.0
    """Simulation time [s]."""
    speed: float = 0.0
    """[m/s]."""
    heading: float = 0.0
    """[rad]."""
    x: float = 0.0
    """[m]."""
    y: float = 0.0
    """[m]."""
    ds: float = 0.0
    rc: float = 0.0
    is_: float = 1.0
    T: float = 0.0
    """The rule trigger (eq. 3) and its terms."""
    t_terms: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """(obstacle, path, state) terms of T."""
    alert: bool = False
    """T is over the threshold, or the learned policy asks for a takeover (``request``)."""
    request: str | None = None
    """The robot gate's request this frame ('p_to' | 'uncertainty'; ``sim.hil.gate``)."""
    p_to: float | None = None
    uncertainty: float | None = None
    model_version: int | None = None
    model: str | None = None
    """The serving model's label (``v<id>``, a path, a shipped name) or None (base alone)."""
    instruction: str = ""
    a_base: tuple[float, float, float] = (0.0, 0.0, 0.0)
    a_mobc: tuple[float, float, float] | None = None
    a_human: tuple[float, float, float] | None = None
    a_exec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    input_seq: int = 0
    """Sequence number of the supervisor input this frame applied."""
    infractions: int = 0
    vehicles: tuple[tuple[float, float, float, float, float, float], ...] = field(
        default=(), repr=False
    )
    """Other vehicles as (x [m], y [m], heading [rad], length [m], width [m], speed [m/s])
    (the scene)."""
    lights: tuple[tuple[float, float, str], ...] = field(default=(), repr=False)
    """Traffic lights as (x [m], y [m], 'red' | 'yellow' | 'green') at their stop lines."""
    lane: int | None = None
    """The ego's lane on its road (0 = leftmost)."""
    latency_ms: float | None = None
    """Estimated input-to-actuation latency of the driving client [ms] (``workflow.control``)."""
    speed_capped: bool = False
    """Manual driving is capped for latency on this frame."""
    mode_reason: str | None = None
    """Why the phase is what it is: the detail of the transition into it (a deadman's
    "no input for 540 ms", an alert's "T=0.71"), or None."""
    desired: tuple[tuple[float, float], ...] = field(default=(), repr=False)
    """The desired trajectory (eq. 3's: the plan's path and speed, stopping for traffic and
    lights) over the trigger's horizon, as (x [m], y [m]) points."""
    views: tuple[np.ndarray, ...] | None = field(default=None, repr=False)
    """(left, middle, right) RGB uint8 (H, W, 3), or None."""
    wall: float = 0.0
    """``time.monotonic()`` when the frame was published."""
