"""The ``roundabout`` module (U -> U): a single-lane roundabout, radius 20 m, four two-way arms.

Laid out in its own frame and placed by a :class:`sim.road.network.Pose` (see
:mod:`sim.road.network`)."""

from __future__ import annotations

import math

from sim.road.network import (
    ARM_ANGLE,
    ARM_ORDER,
    LANE_WIDTH,
    C,
    Leg,
    Manoeuvre,
    ModuleOut,
    N,
    NetBuilder,
    Pose,
    S,
    YieldPoint,
    arm_pose,
    lane_length,
)


def build_roundabout(
    nb: NetBuilder, k: int, pose: Pose, entry: str, exit_n: int, compact: bool = False
) -> ModuleOut:
    """Single-lane roundabout (centre-line radius 20 m) with entry and exit fillets (radius 10 m)
    tangent to the arms and the ring. The ego enters from W and takes exit ``exit_n`` (1..3)."""
    if exit_n not in (1, 2, 3):
        raise ValueError("roundabout exit must be 1, 2 or 3")
    p = f"m{k}"
    R, r, arm_len = 20.0, 10.0, (50.0 if compact else 75.0)
    off = LANE_WIDTH / 2
    fx = -math.sqrt((R + r) ** 2 - (off + r) ** 2)
    center_pose = pose.compose(Pose(arm_len, -off, 0.0))
    # Phases on the ring (centre frame, W arm): entry merges at phi_e, exit leaves at phi_x.
    phi_e = math.atan2(off + r, fx)  # in (pi/2, pi)
    phi_x = math.atan2(-(off + r), fx) + 2 * math.pi  # in (pi, 3pi/2), unwrapped above phi_e
    in_start = {a: f"{p}{a}i" for a in ARM_ORDER}
    in_start["W"] = entry
    names = {a: (f"{p}{a}f", f"{p}{a}e", f"{p}{a}x", f"{p}{a}g", f"{p}{a}o") for a in ARM_ORDER}
    # names: (fillet start on arm, entry point on ring, exit point on ring, arm after exit, arm end)
    ring_lines = (C, N)
    for a in ARM_ORDER:
        ap = arm_pose(center_pose, a)
        f0, e_ring, x_ring, g, o = names[a]
        nb.straight(ap, in_start[a], f0, (-arm_len, off), (fx, off), (S, C), "urban", "roundabout")
        nb.arc(
            ap,
            f0,
            e_ring,
            (fx, off + r),
            r,
            -math.pi / 2,
            math.atan2(-(off + r), -fx),
            True,
            (N, C),
            "roundabout",
            "roundabout",
        )
        nb.arc(
            ap,
            x_ring,
            g,
            (fx, -(off + r)),
            r,
            math.atan2(off + r, -fx),
            math.pi / 2,
            True,
            (N, C),
            "roundabout",
            "roundabout",
        )
        nb.straight(ap, g, o, (fx, -off), (-arm_len, -off), (S, C), "urban", "roundabout")
        if a != "W":
            nb.sources.append((in_start[a], f0))
    # Ring segments, circulating with decreasing phase: entry(a) -> exit(next arm) -> entry(next).
    for i, a in enumerate(ARM_ORDER):
        nxt = ARM_ORDER[(i + 1) % 4]
        rot = ARM_ANGLE[a] - math.pi
        rot_n = ARM_ANGLE[nxt] - math.pi
        ph_e = phi_e + rot
        ph_xn = phi_x + rot_n
        while ph_xn >= ph_e:
            ph_xn -= 2 * math.pi
        cp = center_pose
        nb.arc(
            cp,
            names[a][1],
            names[nxt][2],
            (0, 0),
            R,
            ph_e,
            ph_xn,
            False,
            ring_lines,
            "roundabout",
            "roundabout",
        )
        ph_en = phi_e + rot_n
        while ph_en >= ph_xn:
            ph_en -= 2 * math.pi
        nb.arc(
            cp,
            names[nxt][2],
            names[nxt][1],
            (0, 0),
            R,
            ph_xn,
            ph_en,
            False,
            ring_lines,
            "roundabout",
            "roundabout",
        )
    ring_keys = [(names[a][1], names[ARM_ORDER[(i + 1) % 4]][2]) for i, a in enumerate(ARM_ORDER)]
    ring_keys += [(names[a][2], names[a][1]) for a in ARM_ORDER]
    for i, a in enumerate(ARM_ORDER):
        prev = ARM_ORDER[(i - 1) % 4]
        nxt = ARM_ORDER[(i + 1) % 4]
        fillet = nb.net.get_lane((names[a][0], names[a][1], 0))
        nb.yields.append(
            YieldPoint(
                entry=(names[a][0], names[a][1]),
                circle_upstream=[(names[prev][1], names[a][2]), (names[a][2], names[a][1])],
                merge_point=fillet.position(fillet.length, 0),
                circle_downstream=[(names[a][1], names[nxt][2])],
                ring=ring_keys,
            )
        )
    # Ego legs: W inbound, fillet, ring segments up to the chosen exit, exit fillet, out arm.
    out_arm = ARM_ORDER[exit_n]
    legs = [Leg((entry, names["W"][0], 0), 0.0, arm_len + fx)]
    legs.append(
        Leg(
            (names["W"][0], names["W"][1], 0),
            0.0,
            lane_length(nb, (names["W"][0], names["W"][1], 0)),
        )
    )
    cur = names["W"][1]
    for j in range(1, exit_n + 1):
        arm = ARM_ORDER[j]
        legs.append(Leg((cur, names[arm][2], 0), 0.0, lane_length(nb, (cur, names[arm][2], 0))))
        if j < exit_n:
            legs.append(
                Leg(
                    (names[arm][2], names[arm][1], 0),
                    0.0,
                    lane_length(nb, (names[arm][2], names[arm][1], 0)),
                )
            )
            cur = names[arm][1]
    xr, g, o = names[out_arm][2], names[out_arm][3], names[out_arm][4]
    legs.append(Leg((xr, g, 0), 0.0, lane_length(nb, (xr, g, 0))))
    legs.append(Leg((g, o, 0), 0.0, lane_length(nb, (g, o, 0))))
    ordinal = {1: "first", 2: "second", 3: "third"}[exit_n]
    mans = [
        Manoeuvre(
            "roundabout_exit",
            1,
            0.0,
            f"at the roundabout, take the {ordinal} exit",
            f"roundabout_exit_{exit_n}",
        )
    ]
    exit_pose = arm_pose(center_pose, out_arm).compose(Pose(-arm_len, -off, math.pi))
    return ModuleOut(legs, mans, o, exit_pose, "U", 0, "roundabout")
