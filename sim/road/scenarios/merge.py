"""The ``merge`` module (U -> H): an on-ramp merging from the right into a 3-lane highway.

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


def build_merge(
    nb: NetBuilder, k: int, pose: Pose, entry: str, length: float, compact: bool = False
) -> ModuleOut:
    """On-ramp (60 m straight, 80 m S-curve) joining a 100 m acceleration lane on the right of a
    3-lane highway that extends 120 m upstream (where its traffic comes from)."""
    p = f"m{k}"
    ramp0 = 30.0 if compact else 60.0
    s_len = 60.0 if compact else 80.0
    x1 = ramp0 + s_len  # start of the acceleration lane
    x2 = x1 + 100.0
    end = max(x2 + 40.0, length)
    y_acc = -8.0
    y0 = y_acc - HIGHWAY_LANES * LANE_WIDTH  # lane 0 of the highway
    h0, h1, h2, hx = f"{p}h0", f"{p}h1", f"{p}h2", f"{p}x"
    nb.highway_road(pose, h0, h1, -120.0, x1, y0, "merge")
    nb.highway_road(pose, h1, h2, x1, x2, y0, "merge", extra_right=True)
    nb.highway_road(pose, h2, hx, x2, end, y0, "merge")
    nb.sources.append((h0, h1))
    r1 = f"{p}r1"
    nb.straight(pose, entry, r1, (0.0, 0.0), (ramp0, 0.0), (C, C), "merge_ramp", "merge")
    nb.sine(
        pose,
        r1,
        h1,
        (ramp0, y_acc / 2),
        (x1, y_acc / 2),
        -y_acc / 2,
        math.pi / s_len,
        math.pi / 2,
        (C, C),
        "merge_ramp",
        "merge",
    )
    if k == 0:
        nb.sources.append((entry, r1))
    last = HIGHWAY_LANES - 1
    legs = [
        Leg((entry, r1, 0), 0.0, ramp0),
        Leg((r1, h1, 0), 0.0, s_len),
        Leg((h1, h2, HIGHWAY_LANES), 0.0, 40.0),
        Leg((h1, h2, last), 40.0, 100.0),
        Leg((h2, hx, last), 0.0, end - x2),
    ]
    mans = [Manoeuvre("merge", 3, 40.0, "merge left onto the highway", "change_lane_left")]
    exit_pose = pose.compose(Pose(end, y0, 0.0))
    return ModuleOut(legs, mans, hx, exit_pose, "H", last, "merge")


# ---------------------------------------------------------------------------- urban modules
