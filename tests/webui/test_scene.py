"""The 3D scene's geometry (``webui.scene``): the chase camera sits behind and above the ego
and looks ahead of it, heading-up; vehicles are coloured by relative speed; the road has a
surface and its markings as highway-env types them; the next manoeuvre is found ahead."""

import numpy as np
import pytest

from sim.road.routes import build, get_spec
from webui.scene import (
    CHASE_AHEAD,
    CHASE_BACK,
    chase_pose,
    next_manoeuvre,
    relative_colour,
    road_geometry,
)


@pytest.mark.parametrize("heading", [0.0, 1.0, -2.5])
def test_the_chase_camera_is_heading_up(heading):
    pos, look = chase_pose(10.0, -5.0, heading)
    f = np.array([np.cos(heading), np.sin(heading)])
    ego = np.array([10.0, -5.0])
    assert np.dot(pos[:2] - ego, f) == pytest.approx(-CHASE_BACK)  # behind, along the heading
    assert np.dot(look[:2] - ego, f) == pytest.approx(CHASE_AHEAD)  # looking ahead of the ego
    assert abs(np.cross(f, pos[:2] - ego)) < 1e-9  # on the ego's axis: heading-up
    assert pos[2] < 0.0 and look[2] == 0.0  # above the road (the scene's up is -z)


def test_relative_speed_colours():
    assert relative_colour(20.0, 20.0) == (170, 170, 170)
    r, g, b = relative_colour(5.0, 20.0)  # the ego closes in: red
    assert r > 200 and b < 80
    r, g, b = relative_colour(35.0, 20.0)  # pulling away: blue
    assert b > 200 and r < 80
    assert relative_colour(100.0, 0.0) == relative_colour(50.0, 0.0)  # saturated


def test_road_geometry_and_the_next_manoeuvre():
    route = build(get_spec("long-00"))
    from sim.world.core import World

    w = World(route, seed=0)
    verts, faces, solid, dashed = road_geometry(w.road.network)
    assert len(faces) > 100 and faces.max() < len(verts)
    assert len(solid) > 100 and len(dashed) > 10  # edges solid, dividers dashed
    assert solid.shape[1:] == (2, 3) and dashed.shape[1:] == (2, 3)
    ins = next_manoeuvre(route.instructions, 0.0)
    assert ins is not None and ins.command != "keep_lane" and ins.manoeuvre_s > 0.0
    later = next_manoeuvre(route.instructions, ins.manoeuvre_s + 1.0)
    assert later is None or later.manoeuvre_s > ins.manoeuvre_s


def test_the_alert_notification_updates_and_goes_with_the_alert():
    from webui.panel import Panel
    from workflow.snapshot import Snapshot

    class Note:
        def __init__(self, body: str) -> None:
            self.body, self.removed = body, False

        def remove(self) -> None:
            self.removed = True

    class Client:
        def __init__(self) -> None:
            self.notes: list[Note] = []

        def add_notification(self, title, body, **kw) -> Note:
            assert kw["auto_close_seconds"] is None  # it lasts as long as the alert
            self.notes.append(Note(body))
            return self.notes[-1]

    client = Client()
    ui = Panel.__new__(Panel)  # its alert methods only; no viser server
    ui.server = type("S", (), {"get_clients": lambda self: {7: client}})()
    ui._notes, ui._noted = {}, 0.0

    def snap(speed: float) -> Snapshot:
        return Snapshot(tick=1, state="running", episode=0, route="long-00", agent="weak",
                        mode="takeover_requested", alert=True, T=0.9, speed=speed)  # fmt: skip

    ui._notify(snap(20.0))
    ui._notify(snap(11.0))
    assert len(client.notes) == 1 and "40 km/h" in client.notes[0].body  # updated, not stale
    ui._clear_notes()
    assert client.notes[0].removed and ui._notes == {}
