"""The dashboard's 3D scene (issue "cockpit" 2): the road, the route, the traffic and a chase
camera, drawn in viser from the live loop's snapshots.

* **Road**: the lanes' markings as highway-env gives them (solid edges, dashed dividers), and
  on request a dark road surface (off by default: software WebGL fills it on the CPU), drawn
  once per episode.
* **Route**: the planned path in yellow, the stretch of the next manoeuvre in orange with its
  instruction as a label, the desired trajectory of eq. 3 in green, and the trail the ego left,
  coloured by who drove (grey base, blue MOBC, red the supervisor).
* **Traffic**: other vehicles to scale, coloured by their speed relative to the ego: amber when
  the ego closes in on them (slower), grey near the ego's speed, blue when they pull away.
  Lights as spheres in their state's colour.
* **Camera**: a heading-up chase camera above and behind the ego (about 60 m of road ahead):
  the world turns and slides under a still camera (:class:`Scene`). A user who orbits or
  zooms keeps that view, still following the ego; *Recentre the camera* returns to the chase
  view.

The world's frame is highway-env's: x east, y *down* the map (heading grows clockwise, a right
turn). Seen from +z that is mirrored, so the scene's up is -z and everything sits at z <= 0.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from workflow.snapshot import Snapshot

DRIVER_COLOURS = {"base": (120, 120, 120), "mobc": (30, 110, 255), "human": (255, 60, 60)}
"""Trail colour by who drove (RGB)."""
LIGHT_COLOURS = {"red": (230, 30, 30), "yellow": (240, 200, 0), "green": (30, 200, 60)}
CHASE_BACK, CHASE_UP, CHASE_AHEAD = 14.0, 10.0, 4.0
"""The chase camera: this far behind the ego and above the road, looking at a point this far
ahead of it [m]. With :data:`CHASE_FOV` the ego sits in the lower third and the road is in
sight to well beyond 60 m ahead."""
CHASE_FOV = 1.3
"""The chase camera's field of view as viser takes it [rad] (75 degrees: in a 16:9 canvas
about 45 degrees vertically, measured on screenshots)."""
REL_SPEED_FULL = 8.0
"""Relative speed at which a vehicle's colour saturates [m/s]."""
DASH_ON, DASH_PERIOD = 3.0, 9.0
"""Dashed lane dividers: 3 m painted every 9 m."""


def relative_colour(v_other: float, v_ego: float) -> tuple[int, int, int]:
    """Amber for a vehicle the ego closes in on, grey at the same speed, blue for one pulling
    away (linear up to :data:`REL_SPEED_FULL`; red stays the supervisor's trail)."""
    k = float(np.clip((v_other - v_ego) / REL_SPEED_FULL, -1.0, 1.0))
    grey = np.array([170, 170, 170], float)
    end = np.array([40, 110, 255] if k > 0 else [245, 165, 0], float)
    r, g, b = (int(c) for c in grey + abs(k) * (end - grey))
    return r, g, b


def chase_pose(x: float, y: float, heading: float) -> tuple[np.ndarray, np.ndarray]:
    """The chase camera's (position, look-at) for an ego pose (up is -z)."""
    f = np.array([np.cos(heading), np.sin(heading), 0.0])
    ego = np.array([x, y, 0.0])
    return ego - CHASE_BACK * f + np.array([0.0, 0.0, -CHASE_UP]), ego + CHASE_AHEAD * f


def next_manoeuvre(instructions: list, s: float) -> Any:
    """The first instruction ahead of route position ``s`` [m] that announces a manoeuvre."""
    for ins in instructions:
        if ins.manoeuvre_s > s and ins.command != "keep_lane":
            return ins
    return None


def road_geometry(net: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces) of the lanes' surface and (solid, dashed) marking segments, each
    (n, 2, 3), from a highway-env road network."""
    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    solid: list[np.ndarray] = []
    dashed: list[np.ndarray] = []
    for a in net.graph:
        for b in net.graph[a]:
            for lane in net.graph[a][b]:
                n = max(2, int(lane.length / 4.0) + 1)
                ss = np.linspace(0.0, lane.length, n)
                half = 0.5 * lane.width_at(0.0)
                left = np.array([lane.position(x, -half) for x in ss])
                right = np.array([lane.position(x, half) for x in ss])
                base = sum(len(v) for v in verts)
                verts.append(np.concatenate([left, right]))
                i = np.arange(n - 1)
                faces.append(np.concatenate([
                    np.stack([base + i, base + n + i, base + i + 1], 1),
                    np.stack([base + i + 1, base + n + i, base + n + i + 1], 1)]))  # fmt: skip
                types = getattr(lane, "line_types", None) or (2, 2)
                for edge, kind in ((left, types[0]), (right, types[1])):
                    seg = np.stack([edge[:-1], edge[1:]], 1)
                    if int(kind) in (2, 3):  # continuous
                        solid.append(seg)
                    elif int(kind) == 1:  # striped: painted on DASH_ON of every DASH_PERIOD
                        on = (ss[:-1] % DASH_PERIOD) < DASH_ON
                        dashed.append(seg[on])

    def as3(parts: list[np.ndarray], z: float) -> np.ndarray:
        if not parts:
            return np.zeros((0, 2, 3), np.float32)
        p = np.concatenate(parts)
        return np.concatenate([p, np.full((*p.shape[:2], 1), z)], 2).astype(np.float32)

    if verts:
        v = np.concatenate(verts)
        v3 = np.concatenate([v, np.full((len(v), 1), 0.05)], 1).astype(np.float32)
        f3 = np.concatenate(faces).astype(np.uint32)
    else:
        v3, f3 = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    return v3, f3, as3(solid, -0.02), as3(dashed, -0.02)


class Scene:
    """The 3D scene of one viser server (its calls come from the panel's publisher thread).

    Heading-up without moving the camera: everything but the ego hangs under one frame,
    ``/world``, which is set every published frame to the inverse of the ego's pose, so the ego
    stays at the origin facing +x and the chase camera stays still behind it. (viser's client
    eases camera moves: a camera moved after a car at 90 km/h trailed it by about 1.5 s, and
    the car drove out of its own view.) A user may orbit and zoom freely around the ego; with
    *Camera follows the ego* unticked the scene is drawn in the world's own frame."""

    def __init__(self, srv: Any) -> None:
        self.srv = srv
        self.episode = -1
        self.boxes: list = []
        self.trail: list[tuple[float, float, str]] = []
        self._ghost = None
        self._world = None
        self._ego_size = (5.0, 2.0, 1.6)
        self._ego_box = None
        self._ego_box_size: tuple[float, float, float] | None = None
        self.surface = False
        self._ego = (0.0, 0.0, 0.0)

    def setup(self, x: float, y: float, heading: float) -> None:
        srv = self.srv
        srv.scene.set_up_direction("-z")
        self._world = srv.scene.add_frame("/world", show_axes=False)
        pos, look = chase_pose(0.0, 0.0, 0.0)
        srv.initial_camera.fov = CHASE_FOV
        srv.initial_camera.position, srv.initial_camera.look_at = tuple(pos), tuple(look)
        self._ego = (x, y, heading)
        self.follow = srv.gui.add_checkbox("Camera follows the ego", True)
        recentre = srv.gui.add_button("Recentre the camera")

        @recentre.on_click
        def _(event) -> None:
            self.recentre(event.client)

        self.follow.on_update(lambda _: self.follow_ego(*self._ego))
        # Off by default: in a browser without a GPU (software WebGL) a screen full of road
        # took the CPU the server and the pad's heartbeat need (measured: deadman stops).
        road = srv.gui.add_checkbox("Draw the road surface (needs a GPU)", False)

        @road.on_update
        def _(_) -> None:
            self.surface = bool(road.value)
            self.episode = -1  # redrawn with the next frame
            if not self.surface:
                srv.scene.remove_by_name("/world/road/surface")

    def recentre(self, client: Any) -> None:
        """The chase view: behind and above the ego (at the origin while following, else at its
        place in the world)."""
        x, y, h = (0.0, 0.0, 0.0) if self.follow.value else self._ego
        pos, look = chase_pose(x, y, h)
        with client.atomic():
            client.camera.fov = CHASE_FOV
            client.camera.position = tuple(pos)  # the setter carries look_at along
            client.camera.look_at = tuple(look)

    def draw_route(self, session: Any) -> None:
        """The road and the planned route: static per episode."""
        srv = self.srv
        verts, faces, solid, dashed = road_geometry(session.world.road.network)
        if len(faces) and self.surface:
            srv.scene.add_mesh_simple("/world/road/surface", verts, faces, color=(62, 64, 70),
                                      flat_shading=True)  # fmt: skip
        for name, seg, th in (("solid", solid, 0.25), ("dashed", dashed, 0.2)):
            if len(seg):
                srv.scene.add_line_segments(
                    f"/world/road/{name}", seg, (235, 235, 235), thickness=th
                )
        path = np.asarray(session.route.plan.points, np.float32)
        if len(path) >= 2:
            p3 = np.concatenate([path[:, :2], np.full((len(path), 1), -0.05, np.float32)], 1)
            srv.scene.add_line_segments("/world/plan", np.stack([p3[:-1], p3[1:]], 1), (255, 200, 0),
                                        thickness=0.4)  # fmt: skip
        self.trail = []

    def _manoeuvre(self, session: Any, s_now: float) -> None:
        """The next manoeuvre's stretch of the plan in orange, with its instruction."""
        srv = self.srv
        ins = next_manoeuvre(session.route.instructions, s_now)
        if ins is None:
            srv.scene.add_line_segments(
                "/world/manoeuvre", np.zeros((0, 2, 3), np.float32), (255, 120, 0)
            )
            return
        plan = session.route.plan
        sel = (plan.s >= ins.manoeuvre_s - 15.0) & (plan.s <= ins.manoeuvre_s + 25.0)
        pts = plan.points[sel]
        if len(pts) >= 2:
            p3 = np.concatenate([pts[:, :2], np.full((len(pts), 1), -0.15)], 1).astype(np.float32)
            srv.scene.add_line_segments("/world/manoeuvre", np.stack([p3[:-1], p3[1:]], 1),
                                        (255, 120, 0), thickness=0.7)  # fmt: skip
            mid = pts[len(pts) // 2]
            srv.scene.add_label("/world/manoeuvre/label", ins.text, position=(mid[0], mid[1], -4.0))

    def update(self, s: Snapshot, session: Any, who: str, s_now: float | None) -> None:
        """Draw one snapshot ``s`` (``workflow.snapshot.Snapshot``) of the episode ``session``."""
        import viser.transforms as tf

        srv = self.srv
        if s.episode != self.episode and s.state == "running" and session is not None:
            self.episode = s.episode
            self.draw_route(session)
        if s.state == "running" and (
            not self.trail
            or np.hypot(s.x - self.trail[-1][0], s.y - self.trail[-1][1]) > 1.0
            or self.trail[-1][2] != who
        ):
            self.trail.append((s.x, s.y, who))  # a point per metre, or a new driver
        if session is not None:
            ego = session.world.ego
            self._ego_size = (float(getattr(ego, "LENGTH", 5.0)), float(getattr(ego, "WIDTH", 2.0)),
                              1.6)  # fmt: skip
        with srv.atomic():
            for i, (x, y, h, ln, wd, v) in enumerate(s.vehicles):
                if i >= len(self.boxes):
                    self.boxes.append(srv.scene.add_box(
                        f"/world/traffic/{i}", color=(170, 170, 170), dimensions=(ln, wd, 1.5)))  # fmt: skip
                b = self.boxes[i]
                b.position, b.wxyz, b.visible = (x, y, -0.75), tf.SO3.from_z_radians(h).wxyz, True
                b.color = relative_colour(v, s.speed)
            for b in self.boxes[len(s.vehicles) :]:
                b.visible = False
            for i, (x, y, st) in enumerate(s.lights):
                srv.scene.add_icosphere(f"/world/lights/{i}", radius=0.8, color=LIGHT_COLOURS[st],
                                        position=(x, y, -3.0))  # fmt: skip
            if len(s.desired) >= 2:
                d = np.array([[x, y, -0.2] for x, y in s.desired], np.float32)
                srv.scene.add_line_segments("/world/desired", np.stack([d[:-1], d[1:]], 1),
                                            (0, 230, 120), thickness=0.5)  # fmt: skip
            if len(self.trail) >= 2:
                t = self.trail
                pts = np.array([[[a[0], a[1], -0.1], [b[0], b[1], -0.1]]
                                for a, b in zip(t[:-1], t[1:], strict=True)], np.float32)  # fmt: skip
                cols = np.array([[DRIVER_COLOURS[b[2]]] * 2 for b in t[1:]], np.uint8)
                srv.scene.add_line_segments("/world/trail", pts, cols, thickness=0.6)
            if session is not None and s_now is not None:
                self._manoeuvre(session, s_now)

    def follow_ego(self, x: float, y: float, heading: float) -> None:
        """Keep the ego at the origin, facing +x: ``/world`` gets the inverse of its pose."""
        import viser.transforms as tf

        self._ego = (x, y, heading)
        if self._world is None:
            return
        if self.follow.value:
            rot = tf.SO3.from_z_radians(-heading)
            self._world.wxyz = rot.wxyz
            self._world.position = tuple(-(rot @ np.array([x, y, 0.0])))
        else:
            self._world.wxyz, self._world.position = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        self._draw_ego()

    def _draw_ego(self) -> None:
        """The ego box: made once (and again when its size changes), then only moved."""
        import viser.transforms as tf

        x, y, h = (0.0, 0.0, 0.0) if self.follow.value else self._ego
        pose = ((x, y, -0.8), tf.SO3.from_z_radians(h).wxyz)
        if self._ego_box is None or self._ego_box_size != self._ego_size:
            self._ego_box = self.srv.scene.add_box(
                "/ego", color=(0, 200, 255), dimensions=self._ego_size, position=pose[0],
                wxyz=pose[1])  # fmt: skip
            self._ego_box_size = self._ego_size
        else:
            self._ego_box.position, self._ego_box.wxyz = pose

    def show_ghost(self, x: float, y: float, heading: float, visible: bool) -> None:
        """The replayed frame's ego (magenta), shown only while the Replay tab asks."""
        import viser.transforms as tf

        self._ghost = self.srv.scene.add_box(
            "/world/replay/ego", color=(255, 0, 200), dimensions=(5.0, 2.0, 1.6),
            position=(x, y, -0.8), opacity=0.6, wxyz=tf.SO3.from_z_radians(heading).wxyz,
            visible=visible)  # fmt: skip

    def ghost_visible(self, visible: bool) -> None:
        if self._ghost is not None:
            self._ghost.visible = visible
