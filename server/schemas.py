"""The REST API's request and response bodies: strict pydantic models (no coercion, finite
numbers, no unknown fields) for what clients send, and the session as the API returns it."""

from __future__ import annotations

import unicodedata
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator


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


def _one_line(v: str) -> str:
    # No control, format (bidi overrides) or line / paragraph separator characters: the text
    # is shown in the dashboard and the logs as one line.
    bad = next((c for c in v if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp")), None)
    if bad is not None:
        raise ValueError(f"must be one line of printable text; it holds the character "
                         f"U+{ord(bad):04X} ({unicodedata.category(bad)})")  # fmt: skip
    return v


Line = Annotated[str, AfterValidator(_one_line)]
"""Text a person typed, kept and shown as one line: no control or format characters."""


class ActionIn(Strict):
    steer: Num = Field(0.0, ge=-1.0, le=1.0, description="[-1, 1], positive turns right")
    throttle: Num = Field(0.0, ge=0.0, le=1.0)
    brake: Num = Field(0.0, ge=0.0, le=1.0)
    seq: Int | None = Field(None, ge=0, le=2**62, description="echoed as input_seq once applied")


class PromptIn(Strict):
    text: Line = Field(..., min_length=1, max_length=200)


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
    reviewer: Line = Field(..., min_length=1, max_length=64)
    action: tuple[Num, Num, Num] | None = Field(
        None, description="the corrective [steer, throttle, brake] for the span's frames"
    )
    command: Line | None = Field(None, min_length=1, max_length=200,
                                description="the corrective command (parser text)")  # fmt: skip


class RoundIn(Strict):
    note: Line | None = Field(None, max_length=200)
    """The requester's words, kept on the round (``GET /api/training/rounds``); one line of
    printable text."""


class SessionOut(BaseModel):
    """The live session's latest frame (``workflow.snapshot.Snapshot``, less the scene)."""

    model_config = ConfigDict(populate_by_name=True, use_attribute_docstrings=True)

    tick: int
    """Loop ticks so far (running or not)."""
    state: str
    """'running' | 'paused' | 'loading'."""
    episode: int
    """Episodes started by this server (0-based)."""
    episode_id: int | None
    """The recorded episode's id (``GET /api/episodes/{id}``), None before recording starts."""
    route: str
    agent: str
    """The base agent driving."""
    mode: str
    """The supervision phase: autonomous, takeover_requested, manual, prompt, deadman."""
    frame: int
    """Frame index in the episode (15 Hz)."""
    t: float = Field(title="Time")
    """Simulation time in the episode [s]."""
    speed: float
    """[m/s]."""
    heading: float
    """[rad]."""
    x: float
    """[m]."""
    y: float
    """[m]."""
    ds: float
    """Driving score so far (DS = RC x IS, 0-100)."""
    rc: float
    """Route completion so far [%]."""
    is_: float = Field(alias="is")
    """Infraction score so far (1 = none)."""
    T: float = Field(title="Trigger T")
    """The rule trigger (eq. 3), 0-1; an alert above ``threshold``."""
    t_terms: tuple[float, float, float]
    """(obstacle, path, state) terms of T."""
    alert: bool
    """T is over the threshold, or the learned policy asks for a takeover (``request``)."""
    request: str | None = None
    """The robot gate's request this frame ('p_to' | 'uncertainty'), or None."""
    threshold: float
    """T's alert threshold."""
    p_to: float | None
    """The serving model's takeover probability (calibrated), None without a model."""
    uncertainty: float | None
    """A Bayesian model's epistemic uncertainty, else None."""
    model_version: int | None
    """The serving model's registry version, None for a file or none."""
    model: str | None
    """The serving model's label ('v<id>', a path, a shipped name), None for the base alone."""
    instruction: str
    """The route's current instruction."""
    a_base: tuple[float, float, float]
    """The base agent's (steer, throttle, brake)."""
    a_mobc: tuple[float, float, float] | None
    """MOBC's (steer, throttle, brake), None without a model."""
    a_human: tuple[float, float, float] | None
    """The supervisor's (steer, throttle, brake) in manual mode, else None."""
    a_exec: tuple[float, float, float]
    """What the car executed (steer, throttle, brake)."""
    input_seq: int
    """Sequence number of the supervisor input this frame applied."""
    infractions: int
    """Infractions so far in the episode."""
    lane: int | None
    """The ego's lane on its road (0 = leftmost)."""
    latency_ms: float | None
    """Estimated input-to-actuation latency of the driving client [ms]."""
    speed_capped: bool
    """Manual driving is capped for latency on this frame."""
    mode_reason: str | None = None
    """Why the phase is what it is (a deadman's "no input for 540 ms"), or None."""
    playlist: list[str]
    """The routes the session drives in turn."""
    rate_hz: float
    """The loop's measured rate [Hz]."""
