"""The ``intersection`` module (U -> U): a signalised 4-way junction, one lane each way, protected phases.

Laid out in its own frame and placed by a :class:`sim.road.network.Pose` (see
:mod:`sim.road.network`)."""

from __future__ import annotations

import math

from sim.road.network import (
    ARM_ORDER,
    LANE_WIDTH,
    C,
    Intersection,
    Leg,
    Manoeuvre,
    ModuleOut,
    N,
    NetBuilder,
    Pose,
    S,
    arm_pose,
    lane_length,
)


def build_intersection(
    nb: NetBuilder,
    k: int,
    pose: Pose,
    entry: str,
    turn: str,
    offset_s: float,
    compact: bool = False,
) -> ModuleOut:
    """Signalised 4-way junction. Stop lines 10 m from the centre; right turns on 8 m arcs, left
    turns on 12 m arcs. The ego enters from W and turns ``left``, ``right`` or goes ``straight``.
    Lights serve one arm at a time (W, S, E, N), so no movements conflict."""
    if turn not in ("left", "right", "straight"):
        raise ValueError("turn must be left, right or straight")
    p = f"m{k}"
    b = 10.0
    arm_len = 55.0 if compact else 80.0
    off = LANE_WIDTH / 2
    center_pose = pose.compose(Pose(arm_len, -off, 0.0))
    ins = {a: f"{p}{a}i" for a in ARM_ORDER}
    ins["W"] = entry
    stop = {a: f"{p}{a}s" for a in ARM_ORDER}
    outs = {a: f"{p}{a}o" for a in ARM_ORDER}
    ends = {a: f"{p}{a}z" for a in ARM_ORDER}
    for a in ARM_ORDER:
        ap = arm_pose(center_pose, a)
        nb.straight(
            ap, ins[a], stop[a], (-arm_len, off), (-b, off), (S, C), "urban", "intersection"
        )
        nb.straight(
            ap, outs[a], ends[a], (-b, -off), (-arm_len, -off), (S, C), "urban", "intersection"
        )
        if a != "W":
            nb.sources.append((ins[a], stop[a]))
    # Connectors through the box, written for the W approach and rotated per arm. The right
    # neighbour of an approach is the next arm in ARM_ORDER, straight is two on, left three on.
    for i, a in enumerate(ARM_ORDER):
        ap = arm_pose(center_pose, a)
        right, straight, left = (ARM_ORDER[(i + j) % 4] for j in (1, 2, 3))
        nb.straight(
            ap, stop[a], outs[straight], (-b, off), (b, off), (N, N), "urban", "intersection"
        )
        nb.arc(
            ap,
            stop[a],
            outs[right],
            (-b, b),
            b - off,
            -math.pi / 2,
            0.0,
            True,
            (N, N),
            "turn",
            "intersection",
        )
        nb.arc(
            ap,
            stop[a],
            outs[left],
            (-b, -b),
            b + off,
            math.pi / 2,
            0.0,
            False,
            (N, N),
            "turn",
            "intersection",
        )
    nb.intersections.append(
        Intersection(
            name=f"{p}tl",
            approaches=[(ins[a], stop[a]) for a in ARM_ORDER],
            offset_s=offset_s,
            center=center_pose.apply((0.0, 0.0)),
        )
    )
    out_arm = {"right": "S", "straight": "E", "left": "N"}[turn]
    legs = [
        Leg((entry, stop["W"], 0), 0.0, arm_len - b),
        Leg((stop["W"], outs[out_arm], 0), 0.0, lane_length(nb, (stop["W"], outs[out_arm], 0))),
        Leg((outs[out_arm], ends[out_arm], 0), 0.0, arm_len - b),
    ]
    text = {
        "left": "turn left at the next intersection",
        "right": "turn right at the next intersection",
        "straight": "go straight at the next intersection",
    }[turn]
    mans = [
        Manoeuvre(
            f"turn_{turn}" if turn != "straight" else "straight", 1, 0.0, text, f"turn_{turn}"
        )
    ]
    exit_pose = arm_pose(center_pose, out_arm).compose(Pose(-arm_len, -off, math.pi))
    return ModuleOut(legs, mans, ends[out_arm], exit_pose, "U", 0, "intersection")


# ---------------------------------------------------------------------------- spatial index
