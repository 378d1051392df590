"""The REST API's request and response bodies: strict pydantic models (no coercion, finite
numbers, no unknown fields) for what clients send, and the session as the API returns it."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator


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
    # No control, format (bidi overrides) or line / paragraph separator characters.
    note: str | None = Field(None, max_length=200, pattern=r"^[^\p{Cc}\p{Cf}\p{Zl}\p{Zp}]*$")
    """The requester's words, kept on the round (``GET /api/training/rounds``); one line of
    printable text."""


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
    a_mobc: tuple[float, float, float] | None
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
