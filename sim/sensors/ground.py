"""How a scene looks, and the ground the cameras see: the colours and fog of a condition
(:class:`Look`, :func:`look_for`), and the road surface, lane markings and kerbs of a route's
network, drawn once into a metric top-down map that each camera samples (:class:`GroundMap`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from highway_env.road.lane import LineType

from sim.world.conditions import Condition

if TYPE_CHECKING:
    from sim.road.routes import BuiltRoute


@dataclass(frozen=True)
class Look:
    """Colours and effect strengths for one condition (BGR colours)."""

    sky_top: tuple[int, int, int]
    sky_horizon: tuple[int, int, int]
    grass: tuple[int, int, int]
    road: tuple[int, int, int]
    kerb: tuple[int, int, int]
    line: tuple[int, int, int]
    fog: tuple[int, int, int]
    fog_density: float
    body_gain: float
    """Multiplier on vehicle body colours (night darkens)."""
    night: bool
    rain: float
    wetness: float


def look_for(cond: Condition) -> Look:
    """The palette and effect strengths of a condition."""
    if cond.daylight == "Noon":
        top, hor, grass, road, kerb, line, gain = (
            (220, 170, 90),
            (245, 225, 200),
            (70, 140, 85),
            (95, 95, 98),
            (170, 170, 170),
            (235, 235, 235),
            1.0,
        )
    elif cond.daylight == "Sunset":
        top, hor, grass, road, kerb, line, gain = (
            (140, 90, 80),
            (90, 160, 245),
            (55, 100, 75),
            (80, 82, 92),
            (140, 140, 150),
            (200, 210, 225),
            0.8,
        )
    else:
        top, hor, grass, road, kerb, line, gain = (
            (30, 12, 6),
            (60, 40, 30),
            (18, 30, 18),
            (30, 30, 32),
            (55, 55, 55),
            (95, 95, 95),
            0.35,
        )
    c = cond.cloudiness
    grey_top = tuple(
        int(v) for v in np.array([150, 150, 150]) * (gain if cond.daylight != "Noon" else 1.0)
    )
    top = tuple(int((1 - 0.8 * c) * a + 0.8 * c * b) for a, b in zip(top, grey_top, strict=True))
    hor = tuple(
        int((1 - 0.6 * c) * a + 0.6 * c * b)
        for a, b in zip(hor, (185, 185, 185) if gain > 0.5 else (50, 50, 50), strict=True)
    )
    w = cond.wetness
    road = tuple(int(v * (1 - 0.35 * w)) for v in road)
    fog = hor
    return Look(
        top,
        hor,
        grass,
        road,
        kerb,
        line,
        fog,
        cond.fog_density,
        gain,
        cond.daylight == "Night",
        cond.rain,
        w,
    )


class GroundMap:
    """Top-down texture of a route network, in world metres -> texture pixels."""

    def __init__(self, route: BuiltRoute, look: Look, resolution: float, seed: int) -> None:
        net = route.builder.net
        lanes = [(idx, lane) for idx, lane in ((k, v) for k, v in _iter_lanes(net))]
        pts = np.concatenate([_lane_edges(lane, 0.0, 4.0)[0] for _, lane in lanes])
        lo, hi = pts.min(axis=0) - 60.0, pts.max(axis=0) + 60.0
        res = resolution
        while max((hi - lo) / res) > 7000:
            res *= 1.25
        self.res = res
        self.origin = lo
        w, h = (int(math.ceil(v)) for v in (hi - lo) / res)
        self.size = (w, h)
        rng = np.random.default_rng(seed)
        img = np.empty((h, w, 3), np.uint8)
        img[:] = look.grass
        noise = rng.integers(0, 24, size=(max(h // 16, 1), max(w // 16, 1)), dtype=np.uint8)
        noise = cv2.resize(noise, (w, h), interpolation=cv2.INTER_LINEAR)
        img = cv2.subtract(img, cv2.merge([noise, noise, noise]))
        to_px = self.to_px
        # Kerbs and shoulders under everything, then asphalt, then markings.
        for _, lane in lanes:
            poly = _lane_polygon(lane, lane.width_at(0) / 2 + 0.7)
            cv2.fillPoly(img, [to_px(poly)], look.kerb, lineType=cv2.LINE_AA, shift=2)
        for _, lane in lanes:
            poly = _lane_polygon(lane, lane.width_at(0) / 2 + 0.05)
            cv2.fillPoly(img, [to_px(poly)], look.road, lineType=cv2.LINE_AA, shift=2)
        if look.wetness > 0.5:
            puddle = tuple(
                int(0.5 * a + 0.5 * b) for a, b in zip(look.road, look.sky_horizon, strict=True)
            )
            road_mask = np.all(img == np.array(look.road, np.uint8), axis=2)
            ys, xs = np.nonzero(road_mask[::8, ::8])
            for k in (
                rng.choice(
                    len(ys), size=min(len(ys), int(len(ys) * 0.02 * look.wetness)), replace=False
                )
                if len(ys)
                else []
            ):
                cx, cy = int(xs[k] * 8), int(ys[k] * 8)
                ax = int(rng.integers(3, 10))
                cv2.ellipse(
                    img,
                    (cx, cy),
                    (ax, max(ax // 2, 1)),
                    float(rng.uniform(0, 180)),
                    0,
                    360,
                    puddle,
                    -1,
                    cv2.LINE_AA,
                )
        thick = max(1, int(round(0.3 / res)))
        for _idx, lane in lanes:
            for side, lt in zip(
                (-1, 1), lane.line_types or (LineType.NONE, LineType.NONE), strict=True
            ):
                if lt in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                    edge = _lane_edges(lane, side * lane.width_at(0) / 2, 1.0)[0]
                    cv2.polylines(img, [to_px(edge)], False, look.line, thick, cv2.LINE_AA, shift=2)
                elif lt == LineType.STRIPED:
                    edge, lons = _lane_edges(lane, side * lane.width_at(0) / 2, 1.0)
                    on = (lons % 9.0) < 3.0
                    for seg in _runs(on):
                        if len(seg) > 1:
                            cv2.polylines(
                                img,
                                [to_px(edge[seg])],
                                False,
                                look.line,
                                thick,
                                cv2.LINE_AA,
                                shift=2,
                            )
        for inter in route.builder.intersections:
            for ap in inter.approaches:
                lane = net.get_lane((*ap, 0))
                a = lane.position(lane.length - 0.3, -lane.width_at(0) / 2)
                b = lane.position(lane.length - 0.3, lane.width_at(0) / 2)
                cv2.line(
                    img,
                    tuple(to_px(a[None])[0]),
                    tuple(to_px(b[None])[0]),
                    look.line,
                    max(2, int(0.5 / res)),
                    cv2.LINE_AA,
                    shift=2,
                )
        self.image = img
        # World metres -> texture pixels (affine), and its inverse for the homographies.
        self.A = np.array([[res, 0.0, lo[0]], [0.0, res, lo[1]], [0.0, 0.0, 1.0]])

    def to_px(self, pts: np.ndarray) -> np.ndarray:
        """World points (N, 2) -> int32 texture pixels with 2 fractional bits (``shift=2``)."""
        return np.round((pts - self.origin) / self.res * 4.0).astype(np.int32)


def _iter_lanes(net):
    for a, tos in net.graph.items():
        for b, lanes in tos.items():
            for i, lane in enumerate(lanes):
                yield (a, b, i), lane


def _lane_edges(lane, lateral: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    n = max(2, int(math.ceil(lane.length / step)) + 1)
    lons = np.linspace(0.0, lane.length, n)
    return np.array([lane.position(float(s), lateral) for s in lons]), lons


def _lane_polygon(lane, half: float) -> np.ndarray:
    left = _lane_edges(lane, -half, 1.0)[0]
    right = _lane_edges(lane, half, 1.0)[0]
    return np.concatenate([left, right[::-1]])


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    idx = np.nonzero(mask)[0]
    if len(idx) == 0:
        return []
    splits = np.nonzero(np.diff(idx) > 1)[0] + 1
    return np.split(idx, splits)
