"""The ``exit`` module (H -> U, or H -> H when the route passes it): a highway with a deceleration lane and a right exit ramp.

Laid out in its own frame and placed by a :class:`sim.road.network.Pose` (see
:mod:`sim.road.network`)."""

from __future__ import annotations

import math

from sim.road.network import (
    HIGHWAY_LANES,
    LANE_WIDTH,
    C,
    Leg,
    Manoeuvre,
    ModuleOut,
    NetBuilder,
    Pose,
)


def build_exit(
    nb: NetBuilder,
    k: int,
    pose: Pose,
    entry: str,
    entry_lane: int,
    take: bool,
    compact: bool = False,
) -> ModuleOut:
    """Highway with a 100 m deceleration lane and a 90-degree right exit ramp (radius 40 m)."""
    p = f"m{k}"
    a1 = 60.0 if compact else 120.0
    a2 = a1 + (40.0 if compact else 80.0)  # end of the pre-exit section
    b = a2 + 100.0  # end of the deceleration lane: the ramp diverges here
    end = b + (40.0 if compact else 120.0)
    n = [entry, f"{p}a", f"{p}b", f"{p}c", f"{p}x"]
    nb.highway_road(pose, n[0], n[1], 0.0, a1, 0.0, "exit")
    nb.highway_road(pose, n[1], n[2], a1, a2, 0.0, "exit")
    nb.highway_road(pose, n[2], n[3], a2, b, 0.0, "exit", extra_right=True)
    nb.highway_road(pose, n[3], n[4], b, end, 0.0, "exit")
    if k == 0:
        nb.sources.append((n[0], n[1]))
    r = 40.0
    y_dec = HIGHWAY_LANES * LANE_WIDTH  # deceleration lane centre
    ramp_mid, ramp_end = f"{p}r", f"{p}u"
    nb.arc(
        pose,
        n[3],
        ramp_mid,
        (b, y_dec + r),
        r,
        -math.pi / 2,
        0.0,
        True,
        (C, C),
        "exit_ramp",
        "exit",
    )
    ramp_len = 40.0
    nb.straight(
        pose,
        ramp_mid,
        ramp_end,
        (b + r, y_dec + r),
        (b + r, y_dec + r + ramp_len),
        (C, C),
        "exit_ramp",
        "exit",
    )
    legs: list[Leg] = []
    mans: list[Manoeuvre] = []
    if take:
        # Lane changes to the rightmost lane over the first two segments, then the decel lane.
        l0 = entry_lane
        l1 = min(l0 + 1, HIGHWAY_LANES - 1)
        l2 = HIGHWAY_LANES - 1
        legs.append(Leg((n[0], n[1], l0), 0.0, a1))
        legs.append(Leg((n[1], n[2], l1), 0.0, a2 - a1))
        if l2 != l1:
            legs[-1] = Leg((n[1], n[2], l1), 0.0, (a2 - a1) / 2)
            legs.append(Leg((n[1], n[2], l2), (a2 - a1) / 2, a2 - a1))
        legs.append(Leg((n[2], n[3], HIGHWAY_LANES), 0.0, b - a2))
        legs.append(Leg((n[3], ramp_mid, 0), 0.0, r * math.pi / 2))
        legs.append(Leg((ramp_mid, ramp_end, 0), 0.0, ramp_len))
        take_leg = next(i for i, lg in enumerate(legs) if lg.lane[2] == HIGHWAY_LANES)
        mans.append(
            Manoeuvre("take_exit", take_leg, 0.0, "take the exit on the right", "take_exit")
        )
        exit_pose = pose.compose(Pose(b + r, y_dec + r + ramp_len, math.pi / 2))
        return ModuleOut(legs, mans, ramp_end, exit_pose, "U", 0, "exit")
    lane = min(entry_lane, HIGHWAY_LANES - 1)
    for i in range(4):
        legs.append(Leg((n[i], n[i + 1], lane), 0.0, [a1, a2 - a1, b - a2, end - b][i]))
    mans.append(
        Manoeuvre("pass_exit", 2, 0.0, "keep lane, do not take the exit", "keep_lane", False)
    )
    exit_pose = pose.compose(Pose(end, 0.0, 0.0))
    return ModuleOut(legs, mans, n[4], exit_pose, "H", lane, "exit")
