"""The rule-based takeover trigger T of the paper (eq. 3):

    T = w1 * ReLU(d_min - d) + w2 * |e_path| + w3 * (1 - cos(s, s_hat)),   w = (0.2, 0.4, 0.4)

Every term comes from the world's route-plan quantities (:class:`sim.world.core.PlanQuantities`):

* ``d_min`` and ``d``: the distance to the nearest obstacle kept by the *desired* and by the
  *current* trajectory, read as each trajectory's **minimum clearance over a 3 s horizon**
  (:func:`sim.road.plan.min_clearance`; vehicles predicted at constant velocity). The desired
  trajectory follows the plan's path and speed profile and stops for traffic and red lights
  (IDM, standstill gap 4 m; 3 s horizon), so it keeps its clearance; the current one continues the present
  motion (constant yaw rate and acceleration). Heading into a stopped car, on the planned lane
  or off it, ``d`` falls to 0 while ``d_min`` stays >= 4 m, so ReLU(d_min - d) grows exactly
  when a collision is coming. (The older reading, distances *along* each path to where the
  obstacle sits, is equal for both when the obstacle is on the plan: T stayed at 0.26 while
  greedy drove into a stopped car on its planned lane.) Both are clipped to
  :data:`D_HORIZON` = 4 m, the desired standstill gap: clearance beyond it is safe, and only
  the part of the current clearance *below the safety gap the plan would keep* counts. (Not
  clipping made normal car following an alarm: the plan's IDM keeps a 1.2 s headway, the
  present motion continued for 4 s closes some of it, and the difference of two comfortable
  gaps is no danger; the full-suite false-alarm rate fell from 12.9 to the README's figure.)
  In units of :data:`D_SCALE` (1 m), an imminent collision alone crosses the threshold:
  0.2 x 4 m / 1 m = 0.8 > 0.6; a current clearance of 1 m (3 m short) just reaches it.
* ``e_path``: the path-tracking error (lateral offset from the desired path) in units of
  :data:`E_SCALE` (2 m, half a lane width): a missed turn or exit makes it grow quickly.
* ``cos(s, s_hat)``: cosine similarity of the current and desired driving states, each a vector
  ``[v cos(dpsi), v sin(dpsi), C]`` in the path frame: ``v`` the speed, ``dpsi`` the heading
  relative to the path (0 for the desired state), and ``C`` = :data:`STATE_BIAS` (5 m/s), a
  constant component that keeps the cosine defined when stopped and makes it sensitive to speed
  (stopped when the plan says 10 m/s gives 1 - cos = 0.55; driving the plan exactly gives 0).

T is dimensionless. The default threshold :data:`DEFAULT_THRESHOLD` is configurable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

W_OBSTACLE, W_PATH, W_STATE = 0.2, 0.4, 0.4
D_HORIZON = 4.0
"""Clearances are clipped to this [m]: the desired standstill gap (``sim.road.plan.DESIRED_GAP``)."""
D_SCALE = 1.0
"""Unit of the obstacle term [m]."""
E_SCALE = 2.0
STATE_BIAS = 5.0
DEFAULT_THRESHOLD = 0.6


@dataclass(frozen=True)
class TriggerValue:
    """T and its three weighted terms at one frame (T = obstacle + path + state)."""

    T: float
    obstacle: float
    """w1 * ReLU(d_min - d) / D_SCALE."""
    path: float
    """w2 * |e_path| / E_SCALE."""
    state: float
    """w3 * (1 - cos(s, s_hat))."""


def state_cosine(speed: float, heading_error: float, desired_speed: float) -> float:
    """cos(s, s_hat) with s = [v cos dpsi, v sin dpsi, C] and s_hat = [v*, 0, C]."""
    a = (speed * math.cos(heading_error), speed * math.sin(heading_error), STATE_BIAS)
    b = (desired_speed, 0.0, STATE_BIAS)
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    na = math.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
    nb = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
    return dot / (na * nb)


def compute(
    d_min: float, d: float, e_path: float, speed: float, heading_error: float, desired_speed: float
) -> TriggerValue:
    """Eq. 3 from raw quantities (SI units)."""
    dm = min(d_min, D_HORIZON)
    dc = min(d, D_HORIZON)
    obstacle = W_OBSTACLE * max(dm - dc, 0.0) / D_SCALE
    path = W_PATH * abs(e_path) / E_SCALE
    state = W_STATE * (1.0 - state_cosine(speed, heading_error, desired_speed))
    return TriggerValue(obstacle + path + state, obstacle, path, state)


def from_plan(plan, speed: float) -> TriggerValue:
    """Eq. 3 from a :class:`sim.world.core.PlanQuantities` and the ego speed."""
    return compute(plan.d_min, plan.d, plan.e_path, speed, plan.heading_error, plan.desired_speed)


@dataclass(frozen=True)
class TakeoverTrigger:
    """Requests a takeover when T exceeds ``threshold``."""

    threshold: float = DEFAULT_THRESHOLD

    def __post_init__(self) -> None:
        if not (0.0 < self.threshold < 10.0):
            raise ValueError("trigger threshold must be in (0, 10)")

    def fires(self, value: TriggerValue) -> bool:
        return self.threshold < value.T
