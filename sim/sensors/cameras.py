"""Three ego cameras (left, middle, right) rendered with OpenCV perspective projection.

Geometry (all configurable in :class:`CameraConfig`):

* pinhole cameras with square pixels, horizontal FOV ``fov_deg`` (default 70 degrees), at
  ``height_m`` (1.6 m) above the road and ``forward_m`` (1.0 m) ahead of the ego's centre,
  pitched down by ``pitch_deg`` (3 degrees);
* yaw offsets ``(-60, 0, +60)`` degrees for (left, middle, right): together they cover about
  190 degrees around the front of the car;
* default resolution 256 x 144, frames are ``uint8`` BGR (OpenCV order), shape (H, W, 3).

How a frame is made:

1. The road network is rasterised once per world into a top-down texture (0.25 m/px): grass,
   kerbs, asphalt, lane markings (solid and dashed as the lanes' line types say), stop lines,
   and puddles when wet.
2. Each frame the texture is mapped onto the ground plane with one homography per camera
   (``cv2.warpPerspective``; the ground is flat, so this is an exact perspective projection).
3. Vehicles are 3-D boxes (5 x 2 x 1.5 m), back-face culled, clipped at the near plane and drawn
   far to near (painter's algorithm), with windows and tail lights. Traffic lights are a pole
   and a head with three lamps; the lit lamp shows the light's current colour.
4. The condition's look: exponential fog by depth (per-row for the ground, per-object for
   boxes), daylight palettes (noon, sunset, night with headlight pools and emissive lamps),
   rain streaks, and a wet road (darker asphalt, sky-reflecting puddles, glare near the horizon).

Frames are deterministic: randomness (texture noise, puddles, rain streaks) comes from the route
id, and rain streak patterns are indexed by frame number.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from sim.sensors.ground import GroundMap, Look, look_for

if TYPE_CHECKING:
    from sim.road.routes import BuiltRoute
    from sim.world.core import World


@dataclass(frozen=True)
class CameraConfig:
    """Ego camera rig parameters."""

    width: int = 256
    height: int = 144
    fov_deg: float = 70.0
    """Horizontal field of view [deg]."""
    height_m: float = 1.6
    forward_m: float = 1.0
    pitch_deg: float = 3.0
    """Downward pitch [deg]."""
    yaw_offsets_deg: tuple[float, float, float] = (-60.0, 0.0, 60.0)
    """Yaw of (left, middle, right) relative to the ego heading [deg]; negative is left."""
    draw_distance: float = 130.0
    """Objects beyond this are not drawn [m]."""
    map_resolution: float = 0.25
    """Ground texture resolution [m/px]."""

    def __post_init__(self) -> None:
        if self.width < 32 or self.height < 18:
            raise ValueError("camera resolution must be at least 32x18")
        if not (10.0 <= self.fov_deg <= 150.0):
            raise ValueError("fov_deg must be in [10, 150]")
        if self.height_m <= 0.2:
            raise ValueError("height_m must be > 0.2")
        if len(self.yaw_offsets_deg) != 3:
            raise ValueError("yaw_offsets_deg needs three values (left, middle, right)")

    @property
    def fx(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.fov_deg) / 2)


@dataclass(frozen=True)
class CameraFrames:
    """The three views at one step."""

    left: np.ndarray
    """(H, W, 3) uint8 BGR."""
    middle: np.ndarray
    """(H, W, 3) uint8 BGR."""
    right: np.ndarray
    """(H, W, 3) uint8 BGR."""
    frame: int
    """World frame index."""

    def views(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.left, self.middle, self.right


_FACES = {
    # Box corners: 0-3 bottom (rear-left, rear-right, front-right, front-left), 4-7 top.
    "rear": (0, 1, 5, 4),
    "front": (2, 3, 7, 6),
    "left": (3, 0, 4, 7),
    "right": (1, 2, 6, 5),
    "top": (4, 5, 6, 7),
}
_FACE_IDS = {name: np.array(ids) for name, ids in _FACES.items()}
_FACE_SHADE = {"rear": 0.85, "front": 0.9, "left": 0.7, "right": 0.7, "top": 1.0}
_BODY_COLOURS = [
    (40, 40, 200),
    (200, 120, 40),
    (230, 230, 230),
    (40, 40, 40),
    (60, 160, 60),
    (40, 170, 220),
    (150, 150, 150),
    (140, 60, 120),
]
NEAR = 0.3
VEHICLE_HEIGHT = 1.5


class _Camera:
    """Intrinsics, mount, and the per-condition precomputed layers of one camera."""

    def __init__(
        self, cfg: CameraConfig, yaw_offset: float, look: Look, rng: np.random.Generator, mid: bool
    ) -> None:
        self.cfg = cfg
        self.yaw_offset = yaw_offset
        W, H = cfg.width, cfg.height
        f = cfg.fx
        self.K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
        p = math.radians(cfg.pitch_deg)
        self.pitch = p
        self.v_horizon = H / 2 - f * math.tan(p)
        self.v0 = int(max(0, math.floor(self.v_horizon) + 1))
        rows = np.arange(H, dtype=np.float64) + 0.5
        yprime = (rows - H / 2) / f
        denom = yprime * math.cos(p) + math.sin(p)
        depth = np.where(denom > 1e-6, cfg.height_m / np.maximum(denom, 1e-6), np.inf)
        self.row_depth = depth
        # Background: sky gradient above the horizon, grass below (the warp overwrites it).
        bg = np.empty((H, W, 3), np.uint8)
        t = np.clip(rows / max(self.v_horizon, 1.0), 0.0, 1.0)[:, None]
        sky = (1 - t) * np.array(look.sky_top) + t * np.array(look.sky_horizon)
        bg[:] = sky[:, None, :].astype(np.uint8)
        bg[self.v0 :] = look.grass
        self.background = bg
        k = look.fog_density
        self.fog = k > 0.003
        if self.fog:
            a = np.where(np.isfinite(depth), 1 - np.exp(-k * np.minimum(depth, 1e4)), 0.0).astype(
                np.float32
            )
            a[: self.v0] = 0.0
            self.fog_w2 = np.repeat(a[:, None], W, axis=1)
            self.fog_w1 = (1.0 - self.fog_w2).astype(np.float32)
            self.fog_img = np.empty((H, W, 3), np.uint8)
            self.fog_img[:] = look.fog
        # Additive layers: headlight pool at night, glare on a wet road.
        add = np.zeros((H, W, 3), np.float32)
        if look.night:
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
            d = np.minimum(self.row_depth, 1e4)[:, None].astype(np.float32)
            lat = (xx - W / 2) / f * d
            beam = np.exp(-((lat / (2.5 + 0.12 * d)) ** 2)) * np.exp(-d / 35.0) * (d < 80)
            beam[: self.v0] = 0.0
            add += (beam * (70.0 if mid else 25.0))[..., None] * np.array(
                [0.85, 0.95, 1.0], np.float32
            )
        if look.wetness > 0.5:
            band = np.exp(-(((np.arange(H) - self.v_horizon - 6) / 10.0) ** 2)).astype(np.float32)
            band[: self.v0] = 0
            add += (band[:, None, None] * 35.0 * look.wetness) * np.ones((1, W, 3), np.float32)
        self.additive = add.clip(0, 255).astype(np.uint8) if add.any() else None
        self.rain_bank: list[np.ndarray] = []
        if look.rain > 0:
            for _ in range(6):
                layer = np.zeros((H, W, 3), np.uint8)
                n = int(look.rain * 0.0025 * W * H)
                xs = rng.integers(0, W, n)
                ys = rng.integers(0, H, n)
                ln = rng.integers(5, 14, n)
                for x, y, L in zip(xs, ys, ln, strict=True):
                    cv2.line(
                        layer,
                        (int(x), int(y)),
                        (int(x - L * 0.25), int(y + L)),
                        (110, 110, 110),
                        1,
                        cv2.LINE_AA,
                    )
                self.rain_bank.append(layer)

    def pose(self, ex: float, ey: float, eh: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera centre (3,) and world->camera rotation rows (3, 3) for an ego pose."""
        cfg = self.cfg
        psi = eh + math.radians(self.yaw_offset)
        c = np.array(
            [ex + cfg.forward_m * math.cos(eh), ey + cfg.forward_m * math.sin(eh), cfg.height_m]
        )
        p = self.pitch
        f = np.array([math.cos(p) * math.cos(psi), math.cos(p) * math.sin(psi), -math.sin(p)])
        r = np.array([-math.sin(psi), math.cos(psi), 0.0])
        u = np.array([math.sin(p) * math.cos(psi), math.sin(p) * math.sin(psi), math.cos(p)])
        return c, np.stack([r, -u, f])


class CameraRenderer:
    """Renders a world's three cameras (and a bird's-eye view for people to look at)."""

    def __init__(self, route: BuiltRoute, config: CameraConfig | None = None) -> None:
        self.cfg = config or CameraConfig()
        self.look = look_for(route.spec.condition)
        seed = zlib.crc32(route.id.encode())
        rng = np.random.default_rng(seed)
        self.map = GroundMap(route, self.look, self.cfg.map_resolution, seed)
        self.cams = [
            _Camera(self.cfg, yaw, self.look, rng, mid=(i == 1))
            for i, yaw in enumerate(self.cfg.yaw_offsets_deg)
        ]
        self.lights = _light_geometry(route)

    def render(self, world: World) -> CameraFrames:
        ego = world.ego
        ex, ey, eh = float(ego.position[0]), float(ego.position[1]), float(ego.heading)
        boxes = self._boxes(world, ex, ey)
        views = [self._render_one(cam, ex, ey, eh, boxes, world) for cam in self.cams]
        return CameraFrames(views[0], views[1], views[2], world.frame)

    # -- scene ---------------------------------------------------------------------------

    def _boxes(self, world: World, ex: float, ey: float) -> list[tuple[np.ndarray, tuple, float]]:
        out = []
        dd2 = self.cfg.draw_distance**2
        for v in world.road.vehicles:
            if v is world.ego:
                continue
            x, y = float(v.position[0]), float(v.position[1])
            d2 = (x - ex) ** 2 + (y - ey) ** 2
            if d2 > dd2:
                continue
            colour = _BODY_COLOURS[getattr(v, "hil_id", 0) % len(_BODY_COLOURS)]
            out.append(
                (
                    _box_corners(x, y, float(v.heading), v.LENGTH, v.WIDTH, VEHICLE_HEIGHT),
                    colour,
                    d2,
                )
            )
        return out

    def _render_one(
        self, cam: _Camera, ex: float, ey: float, eh: float, boxes, world: World
    ) -> np.ndarray:
        cfg, look = self.cfg, self.look
        W, H = cfg.width, cfg.height
        img = cam.background.copy()
        C, R = cam.pose(ex, ey, eh)
        # Ground: world (gx, gy, 1) -> camera coords is linear on the z=0 plane.
        M = np.stack([R[:, 0], R[:, 1], -R @ C], axis=1)
        Hm = cam.K @ M @ self.map.A
        T = np.array([[1.0, 0, 0], [0, 1.0, -cam.v0], [0, 0, 1.0]])
        ground = cv2.warpPerspective(
            self.map.image,
            T @ Hm,
            (W, H - cam.v0),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=look.grass,
        )
        img[cam.v0 :] = ground
        if cam.fog:
            img = cv2.blendLinear(img, cam.fog_img, cam.fog_w1, cam.fog_w2)
        # Objects: vehicles and traffic-light parts, far to near.
        items: list[tuple[float, np.ndarray, tuple, str]] = []
        for corners, colour, d2 in boxes:
            items.append((d2, corners, colour, "car"))
        t = world.time
        for pole, head, lamps, key, inter in self.lights:
            d2 = float(np.sum((pole[0, :2] - (ex, ey)) ** 2))
            if d2 > cfg.draw_distance**2:
                continue
            items.append((d2, pole, (60, 60, 60), "pole"))
            items.append((d2 - 0.01, head, (25, 25, 25), ("head", lamps, inter.state(key, t))))
        items.sort(key=lambda it: -it[0])
        half = math.tan(math.radians(cfg.fov_deg) / 2) * 1.2
        for d2, corners, colour, kind in items:
            pc = (corners - C) @ R.T
            z = pc[:, 2]
            if np.all(z < NEAR):
                continue
            xr = pc[:, 0] / np.maximum(z, NEAR)
            if np.all(xr > half) or np.all(xr < -half):
                continue
            fog_a = 1 - math.exp(-look.fog_density * math.sqrt(d2)) if cam.fog else 0.0
            self._draw_box(img, cam, C, R, pc, corners, colour, fog_a, kind)
        if cam.additive is not None:
            img = cv2.add(img, cam.additive)
        if cam.rain_bank:
            img = cv2.add(img, cam.rain_bank[world.frame % len(cam.rain_bank)])
        return img

    def _draw_box(self, img, cam: _Camera, C, R, pc, corners, colour, fog_a: float, kind) -> None:
        look = self.look
        gain = look.body_gain if kind == "car" else max(look.body_gain, 0.5)
        centre = corners.mean(axis=0)
        for name, ids in _FACE_IDS.items():
            face_w = corners[ids]
            fc = face_w.mean(axis=0)
            normal = fc - centre
            if name == "top":
                normal = np.array([0.0, 0.0, 1.0])
            if float(normal @ (C - fc)) <= 0:
                continue
            shade = _FACE_SHADE[name] * gain
            col = _fogged(colour, shade, fog_a, look.fog)
            pts = _project_clipped(cam, pc[ids])
            if pts is None:
                continue
            cv2.fillConvexPoly(img, pts, col, cv2.LINE_AA, shift=2)
            if kind == "car" and name in ("rear", "front"):
                # Window band and, on the rear face, tail lights.
                q = pc[ids]
                win = _sub_quad(q, 0.12, 0.88, 0.62, 0.92)
                wpts = _project_clipped(cam, win)
                if wpts is not None:
                    cv2.fillConvexPoly(
                        img,
                        wpts,
                        _fogged((70, 50, 40), gain, fog_a, look.fog),
                        cv2.LINE_AA,
                        shift=2,
                    )
                if name == "rear":
                    lamp = (40, 40, 255) if look.night else (30, 30, 180)
                    for u0, u1 in ((0.03, 0.2), (0.8, 0.97)):
                        lp = _project_clipped(cam, _sub_quad(q, u0, u1, 0.45, 0.6))
                        if lp is not None:
                            cv2.fillConvexPoly(
                                img,
                                lp,
                                lamp if look.night else _fogged(lamp, 1.0, fog_a, look.fog),
                                cv2.LINE_AA,
                                shift=2,
                            )
                elif look.night:
                    for u0, u1 in ((0.05, 0.2), (0.8, 0.95)):
                        lp = _project_clipped(cam, _sub_quad(q, u0, u1, 0.35, 0.5))
                        if lp is not None:
                            cv2.fillConvexPoly(img, lp, (200, 240, 255), cv2.LINE_AA, shift=2)
            if isinstance(kind, tuple) and name == "rear":
                # The head's rear face (in its own frame) faces approaching traffic: draw lamps.
                _, lamps, state = kind
                for lamp_c, lamp_state in lamps:
                    lc = R @ (lamp_c - C)
                    if lc[2] < NEAR:
                        continue
                    u = cam.K[0, 0] * lc[0] / lc[2] + cam.K[0, 2]
                    v = cam.K[1, 1] * lc[1] / lc[2] + cam.K[1, 2]
                    rad = max(1.5, cam.K[0, 0] * 0.22 / lc[2])
                    lit = lamp_state == state
                    base = {"red": (30, 30, 255), "yellow": (0, 210, 255), "green": (80, 255, 60)}[
                        lamp_state
                    ]
                    col = base if lit else tuple(int(c * 0.18) for c in base)
                    ctr = (int(u * 4), int(v * 4))
                    if lit:
                        halo = tuple(
                            int(0.5 * c + 0.5 * b) for c, b in zip(base, (25, 25, 25), strict=True)
                        )
                        cv2.circle(img, ctr, int(rad * 1.8 * 4), halo, -1, cv2.LINE_AA, shift=2)
                    cv2.circle(img, ctr, int(rad * 4), col, -1, cv2.LINE_AA, shift=2)

    def birdseye(
        self,
        world: World,
        size: int = 400,
        meters: float = 120.0,
        pose: tuple[float, float, float] | None = None,
        at_time: float | None = None,
    ) -> np.ndarray:
        """Top-down view centred on the ego, its heading up, with vehicles, lights and the plan.

        ``pose`` (x, y [m], heading [rad]) and ``at_time`` [s] draw a *recorded* frame instead:
        the ego at that pose, the lights as they were then (their cycle is a function of time),
        and no other traffic (a recording does not hold it)."""
        ego = world.ego
        s = size / meters
        epos = np.array(pose[:2], float) if pose is not None else np.asarray(ego.position, float)
        eh = float(pose[2]) if pose is not None else float(ego.heading)
        # world -> view: rotate so that heading points up (-y in the image).
        c, sn = math.cos(-eh - math.pi / 2), math.sin(-eh - math.pi / 2)
        Rw = np.array([[c, -sn], [sn, c]]) * s
        t = np.array([size / 2, size * 0.65]) - Rw @ epos
        Mw = np.hstack([Rw, t[:, None]])  # world -> view
        A2 = self.map.A[:2]
        Mm = Mw @ np.vstack([A2, [0, 0, 1]])  # map px -> view
        img = cv2.warpAffine(
            self.map.image, Mm, (size, size), flags=cv2.INTER_LINEAR, borderValue=self.look.grass
        )

        def tv(p: np.ndarray) -> np.ndarray:
            return (p @ Rw.T + t).astype(np.float32)

        path = world.route.plan.points
        cv2.polylines(
            img,
            [np.round(tv(path) * 4).astype(np.int32)],
            False,
            (255, 200, 0),
            2,
            cv2.LINE_AA,
            shift=2,
        )
        boxes = (
            [(v, float(v.position[0]), float(v.position[1]), float(v.heading))
             for v in world.road.vehicles]
            if pose is None else [(ego, float(epos[0]), float(epos[1]), eh)]
        )  # fmt: skip
        for v, vx, vy, vh in boxes:
            corners = _box_corners(vx, vy, vh, v.LENGTH, v.WIDTH, 0.0)[:4, :2]
            col = (
                (0, 200, 255)
                if v is world.ego
                else _BODY_COLOURS[getattr(v, "hil_id", 0) % len(_BODY_COLOURS)]
            )
            cv2.fillConvexPoly(
                img, np.round(tv(corners) * 4).astype(np.int32), col, cv2.LINE_AA, shift=2
            )
        for pole, _, _, key, inter in self.lights:
            st = inter.state(key, world.time if at_time is None else at_time)
            col = {"red": (0, 0, 255), "yellow": (0, 220, 255), "green": (0, 220, 0)}[st]
            p = tv(pole[0, :2][None])[0]
            cv2.circle(img, (int(p[0]), int(p[1])), 4, col, -1, cv2.LINE_AA)
        return img


def _fogged(colour, shade: float, fog_a: float, fog) -> tuple[int, int, int]:
    return tuple(int((1 - fog_a) * c * shade + fog_a * f) for c, f in zip(colour, fog, strict=True))  # type: ignore[return-value]


def _box_corners(x: float, y: float, h: float, L: float, W: float, Hb: float) -> np.ndarray:
    c, s = math.cos(h), math.sin(h)
    fwd, right = np.array([c, s]), np.array([-s, c])
    base = [(-L / 2, -W / 2), (-L / 2, W / 2), (L / 2, W / 2), (L / 2, -W / 2)]
    pts = [np.array([x, y]) + a * fwd + b * right for a, b in base]
    bottom = [(p[0], p[1], 0.0) for p in pts]
    top = [(p[0], p[1], Hb) for p in pts]
    return np.array(bottom + top)


def _sub_quad(q: np.ndarray, u0: float, u1: float, v0: float, v1: float) -> np.ndarray:
    """Sub-rectangle of a face quad (corners bl, br, tr, tl) in face coordinates [0, 1]^2."""
    bl, br, tr, tl = q

    def at(u: float, v: float) -> np.ndarray:
        bottom = bl + (br - bl) * u
        top = tl + (tr - tl) * u
        return bottom + (top - bottom) * v

    return np.array([at(u0, v0), at(u1, v0), at(u1, v1), at(u0, v1)])


def _project_clipped(cam: _Camera, poly: np.ndarray) -> np.ndarray | None:
    """Clip a camera-frame polygon at the near plane and project it (int32, 2 fractional bits)."""
    z = poly[:, 2]
    if np.all(z < NEAR):
        return None
    if np.any(z < NEAR):
        out = []
        n = len(poly)
        for i in range(n):
            a, b = poly[i], poly[(i + 1) % n]
            ina, inb = a[2] >= NEAR, b[2] >= NEAR
            if ina:
                out.append(a)
            if ina != inb:
                t = (NEAR - a[2]) / (b[2] - a[2])
                out.append(a + t * (b - a))
        if len(out) < 3:
            return None
        poly = np.array(out)
    K = cam.K
    u = K[0, 0] * poly[:, 0] / poly[:, 2] + K[0, 2]
    v = K[1, 1] * poly[:, 1] / poly[:, 2] + K[1, 2]
    pts = np.stack([u, v], axis=1)
    pts = np.minimum(np.maximum(pts, -4000.0), 4000.0)  # np.clip's result, without its overhead
    return np.round(pts * 4).astype(np.int32)


def _light_geometry(route: BuiltRoute):
    """Pole and head boxes, and lamp centres, for every intersection approach."""
    out = []
    net = route.builder.net
    for inter in route.builder.intersections:
        for key in inter.approaches:
            lane = net.get_lane((*key, 0))
            lon = lane.length - 0.5
            h = lane.heading_at(lon)
            base = lane.position(lon, lane.width_at(lon) / 2 + 1.2)
            pole = _box_corners(float(base[0]), float(base[1]), h, 0.2, 0.2, 3.0)
            # The head faces approaching traffic: its "rear" face (local -x) looks upstream.
            head = _box_corners(float(base[0]), float(base[1]), h, 0.4, 0.6, 4.6)
            head[:4, 2] = 3.0
            back = lane.position(lon - 0.21, lane.width_at(lon) / 2 + 1.2)
            lamps = [
                (np.array([back[0], back[1], 4.25]), "red"),
                (np.array([back[0], back[1], 3.8]), "yellow"),
                (np.array([back[0], back[1], 3.35]), "green"),
            ]
            out.append((pole, head, lamps, key, inter))
    return out
