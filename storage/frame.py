"""The frame as stored: one definition of its fields, with their shapes and units.

:class:`FrameRow` is the frame a recorder writes (``workflow.recording.frame_row`` turns the
simulator's :class:`sim.hil.episode.FrameRecord` into one), validated on construction. The rest of
storage follows it: the database table (``storage.models.Frame``, whose columns
``tests/test_contract.py`` checks against these fields, names, order and nullability) and the
Parquet export schema (``storage.export.FRAME_SCHEMA``, derived from these fields), and
:meth:`FrameRow.to_row` is the insert the writer runs.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, fields

from sim.vocab import INTERVENTIONS, N_TARGETS, VIEWS


class MalformedRecord(ValueError):
    """A frame row that fails validation (the reason is the message)."""


def _vec(name: str, v: object, n: int | None = None) -> tuple[float, ...]:
    if not isinstance(v, list | tuple):
        raise MalformedRecord(f"{name} must be a sequence of numbers, got {type(v).__name__}")
    try:
        out = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise MalformedRecord(f"{name} must hold numbers") from None
    if n is not None and len(out) != n:
        raise MalformedRecord(f"{name} must have {n} values, got {len(out)}")
    if not all(math.isfinite(x) for x in out):
        raise MalformedRecord(f"{name} must be finite")
    return out


@dataclass(frozen=True)
class FrameRow:
    """One frame as stored. Validated on construction (raises :class:`MalformedRecord`)."""

    episode_id: int
    index: int
    """Control step (15 Hz)."""
    time: float
    """Simulation time [s]."""
    motion: tuple[float, ...]
    """Motion state vector (``sim.vocab.MOTION_FIELDS`` order, 12 values)."""
    a_base: tuple[float, float, float]
    """[steer in -1..1, throttle 0..1, brake 0..1] proposed by the running policy."""
    a_human: tuple[float, float, float] | None
    """The supervisor's action, or None without intervention."""
    a_exec: tuple[float, float, float]
    """The executed action."""
    intervention: str = "none"
    """'none' | 'prompt' | 'manual'."""
    prompt: str | None = None
    instruction: str = ""
    t_value: float = 0.0
    """Trigger T (dimensionless) and its three terms."""
    t_obstacle: float = 0.0
    t_path: float = 0.0
    t_state: float = 0.0
    p_to: float | None = None
    """Takeover probability in [0, 1], when a learned policy ran."""
    uncertainty: float | None = None
    model_version_id: int | None = None
    targets: tuple[float, ...] | None = None
    """Route target points in the ego frame: ``N_TARGETS`` ``(forward, right)`` pairs [m],
    flattened (``sim.road.plan.RoutePlan.targets``)."""
    a_mobc: tuple[float, float, float] | None = None
    """MOBC's own proposal before the eq. 4 blend, when a learned policy ran."""
    img_left: bytes | None = None
    """JPEG bytes (about 6-9 kB at 256x144, quality 85)."""
    img_middle: bytes | None = None
    img_right: bytes | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.episode_id, int) or self.episode_id <= 0:
            raise MalformedRecord(f"episode_id must be a positive int, got {self.episode_id!r}")
        if not isinstance(self.index, int) or self.index < 0:
            raise MalformedRecord(f"index must be a non-negative int, got {self.index!r}")
        if not isinstance(self.time, int | float) or not math.isfinite(self.time) or self.time < 0:
            raise MalformedRecord(f"time must be a finite number >= 0, got {self.time!r}")
        object.__setattr__(self, "motion", _vec("motion", self.motion))
        for name in ("a_base", "a_exec"):
            object.__setattr__(self, name, _check_action(name, getattr(self, name)))
        if self.intervention not in INTERVENTIONS:
            raise MalformedRecord(
                f"intervention must be one of {INTERVENTIONS}, got {self.intervention!r}"
            )
        if self.intervention == "none":
            if self.a_human is not None:
                raise MalformedRecord("a_human is set but intervention is 'none'")
        else:
            if self.a_human is None:
                raise MalformedRecord(f"intervention {self.intervention!r} needs a_human")
            object.__setattr__(self, "a_human", _check_action("a_human", self.a_human))
        if self.targets is not None:
            object.__setattr__(self, "targets", _vec("targets", self.targets, 2 * N_TARGETS))
        if self.a_mobc is not None:
            object.__setattr__(self, "a_mobc", _check_action("a_mobc", self.a_mobc))
        if self.p_to is not None and not (0.0 <= self.p_to <= 1.0):
            raise MalformedRecord(f"p_to must be in [0, 1], got {self.p_to!r}")
        for name in ("t_value", "t_obstacle", "t_path", "t_state"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise MalformedRecord(f"{name} must be finite, got {v!r}")
        for name in (f"img_{v}" for v in VIEWS):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, bytes) or not v.startswith(b"\xff\xd8")):
                raise MalformedRecord(f"{name} must be JPEG bytes")

    @property
    def labelled(self) -> bool:
        return self.intervention != "none"

    def to_row(self) -> dict:
        """The insert into ``frames``: every field, vectors as lists (JSON columns)."""
        return {f.name: _stored(getattr(self, f.name)) for f in fields(self)}


def _stored(v: object) -> object:
    return list(v) if isinstance(v, tuple) else v


@dataclass(frozen=True)
class Column:
    """One field of the stored frame, as the table and the export see it."""

    name: str
    kind: str
    """'int' | 'float' | 'str' | 'bytes' | 'vector' (a sequence of floats)."""
    nullable: bool


_KINDS = {int: "int", float: "float", str: "str", bytes: "bytes", tuple: "vector"}


def frame_columns() -> tuple[Column, ...]:
    """The stored frame's fields in order, with their kinds, read off :class:`FrameRow`."""
    out = []
    for name, hint in typing.get_type_hints(FrameRow).items():
        args = typing.get_args(hint) if typing.get_origin(hint) is not tuple else (hint,)
        nullable = type(None) in args
        (base,) = [a for a in args if a is not type(None)] or [hint]
        out.append(Column(name, _KINDS[typing.get_origin(base) or base], nullable))
    return tuple(out)


def _check_action(name: str, a: object) -> tuple[float, float, float]:
    s, t, b = _vec(name, a, 3)
    if not (-1.0 <= s <= 1.0 and 0.0 <= t <= 1.0 and 0.0 <= b <= 1.0):
        raise MalformedRecord(
            f"{name} out of range: steer in [-1,1], throttle and brake in [0,1], got {a!r}"
        )
    return (s, t, b)
