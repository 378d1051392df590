"""Ego control: the (steer, throttle, brake) action and its mapping to highway-env's dynamics.

highway-env's kinematic bicycle takes a longitudinal acceleration [m/s^2] and a front-wheel
steering angle [rad] (its ``ContinuousAction`` order is ``[acceleration, steering]``). Our action
is the CARLA-style triple. The mapping is linear and documented by the constants below:

    acceleration = THROTTLE_ACCEL * throttle - BRAKE_DECEL * brake        [m/s^2]
    steering     = STEER_MAX_RAD * steer                                   [rad]

Positive steer turns right (heading increases toward +y, the right-hand side of the road in
highway-env's frame), as in CARLA. The inverse (:func:`from_dynamics`) returns the canonical
action, with throttle and brake never both positive; for such actions the round trip is exact to
float precision, so logged human actions replay identically. An action that presses both pedals
is reproduced by its canonical equivalent, which yields the same dynamics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

THROTTLE_ACCEL = 4.0
"""Acceleration at full throttle [m/s^2]."""
BRAKE_DECEL = 8.0
"""Deceleration at full brake [m/s^2] (about 0.8 g)."""
STEER_MAX_RAD = 0.6
"""Front-wheel angle at full steer [rad] (about 34 degrees); gives a ~8 m turning radius."""
HIGHWAY_ENV_ACCEL_RANGE = (-BRAKE_DECEL, THROTTLE_ACCEL)
"""``acceleration_range`` for highway-env's ``ContinuousAction`` that matches this mapping."""
HIGHWAY_ENV_STEER_RANGE = (-STEER_MAX_RAD, STEER_MAX_RAD)
"""``steering_range`` for highway-env's ``ContinuousAction`` that matches this mapping."""


@dataclass(frozen=True)
class Action:
    """One ego control command, held for one control step."""

    steer: float = 0.0
    """Steering in [-1, 1]; positive turns right."""
    throttle: float = 0.0
    """Throttle in [0, 1]."""
    brake: float = 0.0
    """Brake in [0, 1]; the executed brake may be continuous, the training label is brake > 0.5."""

    def __post_init__(self) -> None:
        for name, lo in (("steer", -1.0), ("throttle", 0.0), ("brake", 0.0)):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not np.isfinite(v):
                raise ValueError(f"Action.{name} must be a finite number, got {v!r}")
            if not (lo - 1e-9 <= v <= 1.0 + 1e-9):
                raise ValueError(f"Action.{name}={v} is outside [{lo}, 1]")

    @classmethod
    def clipped(cls, steer: float, throttle: float, brake: float) -> Action:
        """Build an action, clipping each channel into its range (for controllers)."""
        return cls(
            float(np.clip(steer, -1.0, 1.0)),
            float(np.clip(throttle, 0.0, 1.0)),
            float(np.clip(brake, 0.0, 1.0)),
        )

    def as_array(self) -> np.ndarray:
        """``[steer, throttle, brake]`` as float32."""
        return np.array([self.steer, self.throttle, self.brake], dtype=np.float32)

    @classmethod
    def from_array(cls, a: np.ndarray | list[float]) -> Action:
        """Inverse of :meth:`as_array` (validates ranges)."""
        return cls(float(a[0]), float(a[1]), float(a[2]))

    def mirrored(self) -> Action:
        """The action for the left-right mirrored scene (steer negated)."""
        return Action(-self.steer, self.throttle, self.brake)


def to_dynamics(action: Action) -> tuple[float, float]:
    """Map an action to highway-env's ``(acceleration [m/s^2], steering [rad])``."""
    accel = THROTTLE_ACCEL * action.throttle - BRAKE_DECEL * action.brake
    return accel, STEER_MAX_RAD * action.steer


def from_dynamics(acceleration: float, steering: float) -> Action:
    """Canonical action producing the given acceleration and steering (clipped to range)."""
    if acceleration >= 0:
        throttle, brake = acceleration / THROTTLE_ACCEL, 0.0
    else:
        throttle, brake = 0.0, -acceleration / BRAKE_DECEL
    return Action.clipped(steering / STEER_MAX_RAD, throttle, brake)


def to_highway_env(action: Action) -> np.ndarray:
    """The normalised ``[acceleration, steering]`` in [-1, 1] for highway-env's ContinuousAction
    configured with :data:`HIGHWAY_ENV_ACCEL_RANGE` and :data:`HIGHWAY_ENV_STEER_RANGE`."""
    accel, steer = to_dynamics(action)
    lo, hi = HIGHWAY_ENV_ACCEL_RANGE
    return np.array([(accel - lo) / (hi - lo) * 2 - 1, steer / STEER_MAX_RAD], dtype=np.float32)
