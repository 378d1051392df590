"""Camera render tests: frames are non-blank, deterministic and geometrically right."""

import numpy as np
import pytest

from sim.road.routes import get_route
from sim.sensors.cameras import CameraConfig, CameraRenderer
from sim.world.core import World
from tests.sim.helpers import EMPTY, place_ego, route_of


def _highway_route():
    return route_of("highway")


def _intersection_route():
    return route_of("intersection")


def _place_ego(w: World, lane_index, lon: float) -> None:
    place_ego(w, lane_index, lon)


def _diff_mask(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a.astype(int) - b.astype(int)).sum(axis=2) > 40


def test_frames_are_non_blank_and_have_sky_and_road():
    w = World(_highway_route(), config=EMPTY)
    f = w.render()
    for img in f.views():
        assert img.shape == (144, 256, 3) and img.dtype == np.uint8
        assert img.std() > 10  # not blank
        # Sky above the horizon differs from the ground below it.
        assert np.abs(img[:20].mean(axis=(0, 1)) - img[-20:].mean(axis=(0, 1))).sum() > 30
    # The road straight ahead (bottom centre of the middle view) is asphalt grey, not grass.
    patch = f.middle[-15:, 118:138].reshape(-1, 3).mean(axis=0)
    assert abs(patch[0] - patch[1]) < 20 and abs(patch[1] - patch[2]) < 20


def test_car_20m_ahead_in_ego_lane_is_centred_in_middle_view():
    route = _highway_route()
    w = World(route, config=EMPTY)
    lane_idx = (route.legs[0].lane[0], route.legs[0].lane[1], 1)
    _place_ego(w, lane_idx, 20.0)
    base = w.render()
    w.traffic.spawn_at(lane_idx, 40.0)
    f = w.render()
    m = _diff_mask(base.middle, f.middle)
    assert m.sum() > 50, "car not visible in the middle view"
    ys, xs = np.nonzero(m)
    cx = (xs.min() + xs.max()) / 2
    assert abs(cx - 128) < 8, f"car centre at x={cx}, expected the image centre"
    # Its bottom edge sits below the horizon, its top above the bottom of the image.
    assert ys.max() > 72 and ys.min() < 100
    # Apparent width: a 2 m wide car at ~20 m (camera 1 m ahead of the ego centre).
    fx = CameraConfig().fx
    expected = fx * 2.0 / (20.0 - 1.0 - 2.5)
    assert 0.7 * expected < xs.max() - xs.min() < 1.5 * expected
    assert _diff_mask(base.left, f.left).sum() == 0
    assert _diff_mask(base.right, f.right).sum() == 0


def test_car_level_in_left_lane_is_in_left_view_not_right():
    route = _highway_route()
    w = World(route, config=EMPTY)
    road = route.legs[0].lane[:2]
    _place_ego(w, (*road, 1), 30.0)
    base = w.render()
    w.traffic.spawn_at((*road, 0), 30.0)
    f = w.render()
    assert _diff_mask(base.left, f.left).sum() > 200
    assert _diff_mask(base.right, f.right).sum() == 0
    # Mirror: a car level in the right lane shows in the right view only.
    w2 = World(route, config=EMPTY)
    _place_ego(w2, (*road, 1), 30.0)
    base2 = w2.render()
    w2.traffic.spawn_at((*road, 2), 30.0)
    f2 = w2.render()
    assert _diff_mask(base2.right, f2.right).sum() > 200
    assert _diff_mask(base2.left, f2.left).sum() == 0


def _red_pixels(img: np.ndarray) -> int:
    b, g, r = (img[..., i].astype(int) for i in range(3))
    return int(((r > 200) & (g < 90) & (b < 90)).sum())


def _green_pixels(img: np.ndarray) -> int:
    b, g, r = (img[..., i].astype(int) for i in range(3))
    return int(((g > 200) & (r < 140) & (b < 120)).sum())


def test_red_light_ahead_is_visible_in_middle_view():
    route = _intersection_route()
    w = World(route, config=EMPTY)
    approach = route.legs[0].lane
    lane = w.road.network.get_lane(approach)
    _place_ego(w, approach, lane.length - 20.0)
    inter = w.road.light_of[approach[:2]]
    # Pick times when the ego's approach is red, then green.
    t_red = next(t for t in np.arange(0, 60, 0.5) if inter.state(approach[:2], t) == "red")
    t_green = next(t for t in np.arange(0, 60, 0.5) if inter.state(approach[:2], t) == "green")
    w.time = w.road.time = float(t_red)
    red = w.render().middle
    w.time = w.road.time = float(t_green)
    green = w.render().middle
    assert _red_pixels(red) >= 3, "red lamp not visible"
    assert _green_pixels(green) >= 3, "green lamp not visible"
    assert _red_pixels(green) < _red_pixels(red)
    # The lamp is in the upper right of the view (pole on the right of the lane, above the camera).
    ys, xs = np.nonzero((red[..., 2] > 200) & (red[..., 1] < 90))
    assert xs.mean() > 128 and ys.mean() < 72


def test_frames_are_deterministic_for_a_seed():
    a = World("tiny-02", seed=3)
    b = World("tiny-02", seed=3)
    from sim.world.control import Action

    for _ in range(30):
        a.step(Action(0.0, 0.3, 0.0))
        b.step(Action(0.0, 0.3, 0.0))
    for x, y in zip(a.render().views(), b.render().views(), strict=True):
        assert np.array_equal(x, y)


def _frame_in(cond_name: str, rid: str = "tiny-02", empty: bool = True) -> np.ndarray:
    """The middle view of ``rid``'s first frame under another weather condition."""
    from sim.road.routes import BuiltRoute
    from sim.world.conditions import condition_by_name

    base = get_route(rid)
    spec = base.spec.__class__(**{**base.spec.__dict__, "condition": condition_by_name(cond_name)})
    r = BuiltRoute(
        spec, base.builder, base.legs, base.manoeuvres, base.plan, base.instructions, base.scenarios
    )
    return World(r, config=EMPTY if empty else None).render().middle


@pytest.mark.parametrize(
    ("bright", "dark"), [("ClearNoon", "ClearNight"), ("ClearNoon", "HardRainNight")]
)
def test_daylight_and_weather_change_the_look(bright, dark):
    frame = _frame_in
    a, b = frame(bright), frame(dark)
    assert a.mean() > b.mean() + 40  # night is darker
    if "Rain" in dark:
        # Rain streaks: thin bright vertical-ish lines make the sky far less uniform.
        assert b[:40].std() > frame("ClearNight")[:40].std()


def test_fog_fades_distant_ground_toward_the_fog_colour():
    from sim.sensors.ground import look_for
    from sim.world.conditions import condition_by_name

    foggy = "HardRainNoon"
    look = look_for(condition_by_name(foggy))
    assert look.fog_density > look_for(condition_by_name("ClearNoon")).fog_density
    cam = CameraRenderer(get_route("tiny-02")).cams[1]
    fog_col = np.array(look.fog, np.float32)

    def to_fog(img: np.ndarray, rows: slice) -> float:
        # Mean colour distance to the fog colour over ground rows (rain streaks are thin:
        # the median per row resists them).
        px = img[rows].astype(np.float32)
        return float(np.median(np.linalg.norm(px - fog_col, axis=2)))

    far = slice(cam.v0 + 1, cam.v0 + 4)  # just under the horizon: hundreds of metres away
    near = slice(-6, None)  # the bottom rows: a few metres ahead
    fogged = _frame_in(foggy)
    clear = _frame_in("ClearNoon")
    # Under fog the distant ground has nearly become the fog colour, the near ground has not.
    assert to_fog(fogged, far) < 0.5 * to_fog(fogged, near)
    # And it is fog, not the scene: in clear weather distant ground keeps its contrast.
    assert to_fog(fogged, far) / to_fog(fogged, near) < 0.5 * to_fog(clear, far) / to_fog(
        clear, near
    )


def test_camera_config_is_validated():
    with pytest.raises(ValueError):
        CameraConfig(width=8)
    with pytest.raises(ValueError):
        CameraConfig(fov_deg=200)
