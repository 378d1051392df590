"""The ``highway`` module (H -> H): a straight 3-lane highway in three segments, with optional lane changes.

Laid out in its own frame and placed by a :class:`sim.road.network.Pose` (see
:mod:`sim.road.network`)."""

from __future__ import annotations

import numpy as np

from sim.road.network import (
    HIGHWAY_LANES,
    Leg,
    Manoeuvre,
    ModuleOut,
    NetBuilder,
    Pose,
)


def build_highway(
    nb: NetBuilder,
    k: int,
    pose: Pose,
    entry: str,
    entry_lane: int,
    length: float,
    changes: list[int],
) -> ModuleOut:
    """Straight highway split in 3 segments; ``changes`` lists lane-change directions (-1 left,
    +1 right) performed at the segment boundaries, in order (at most 2)."""
    p = f"m{k}"
    xs = [0.0, length / 3, 2 * length / 3, length]
    nodes = [entry, f"{p}b", f"{p}c", f"{p}x"]
    for i in range(3):
        nb.highway_road(pose, nodes[i], nodes[i + 1], xs[i], xs[i + 1], 0.0, "highway")
    if k == 0:
        nb.sources.append((nodes[0], nodes[1]))
    lane = entry_lane
    legs: list[Leg] = []
    mans: list[Manoeuvre] = []
    seg_lanes = [lane]
    for c in changes[:2]:
        lane = int(np.clip(lane + c, 0, HIGHWAY_LANES - 1))
        seg_lanes.append(lane)
    while len(seg_lanes) < 3:
        seg_lanes.append(seg_lanes[-1])
    for i in range(3):
        legs.append(Leg((nodes[i], nodes[i + 1], seg_lanes[i]), 0.0, xs[i + 1] - xs[i]))
        if i > 0 and seg_lanes[i] != seg_lanes[i - 1]:
            left = seg_lanes[i] < seg_lanes[i - 1]
            side = "left" if left else "right"
            mans.append(
                Manoeuvre(
                    "lane_left" if left else "lane_right",
                    i,
                    0.0,
                    f"change to the {side} lane",
                    f"change_lane_{side}",
                )
            )
    exit_pose = pose.compose(Pose(length, 0.0, 0.0))
    return ModuleOut(legs, mans, nodes[3], exit_pose, "H", seg_lanes[2], "highway")
