"""The video HUD (``sim.video.compose``, issue "open"): the band's colour says who drives, the
trigger and P_to bars fill to their values, and an infraction shows in red for
``INFRACTION_HOLD_S`` and then goes. Pixel checks on the composed (BGR) frame, before encoding."""

from __future__ import annotations

import numpy as np

from sim.video import (
    BEV,
    DRIVER_COLOURS,
    HEIGHT,
    INFRACTION_HOLD_S,
    VIEW_H,
    WIDTH,
    VideoFrame,
    compose,
    driver_of,
)


def frame(**kw) -> VideoFrame:
    views = tuple(np.full((144, 256, 3), 40 * (i + 1), np.uint8) for i in range(3))
    base = dict(views=views, birdseye=np.zeros((400, 400, 3), np.uint8), time=10.0, speed=8.0,
                instruction="turn left at the next intersection", driver="base")  # fmt: skip
    return VideoFrame(**(base | kw))


def red_pixels(img: np.ndarray) -> int:
    """Pixels of the infraction text's red (BGR 60, 60, 255), in the HUD panel."""
    panel = img[VIEW_H:, BEV:].astype(int)
    return int(((panel[..., 2] > 200) & (panel[..., 0] < 120) & (panel[..., 1] < 120)).sum())


def test_the_band_is_the_colour_of_who_drives():
    for who in ("base", "mobc", "supervisor"):
        img = compose(frame(driver=who, intervention="manual" if who == "supervisor" else "none"))
        assert img.shape == (HEIGHT, WIDTH, 3)
        assert tuple(img[VIEW_H + 3, BEV + 3]) == DRIVER_COLOURS[who], who
    assert len({DRIVER_COLOURS[w] for w in ("base", "mobc", "supervisor")}) == 3


def test_views_sit_across_the_top():
    img = compose(frame())
    for i in range(3):
        assert (img[:VIEW_H, i * 256 : (i + 1) * 256] == 40 * (i + 1)).all()


def test_an_infraction_shows_in_red_for_its_hold_time_then_goes():
    assert red_pixels(compose(frame())) == 0
    fresh = compose(frame(infractions=((9.0, "collision_vehicle"),)))
    assert red_pixels(fresh) > 50
    old = compose(frame(infractions=((10.0 - INFRACTION_HOLD_S - 0.5, "red_light"),)))
    assert red_pixels(old) == 0


def test_the_bars_fill_with_t_and_p_to():
    def filled(img: np.ndarray, colour: tuple) -> int:
        return int((img[VIEW_H:, BEV:] == colour).all(axis=-1).sum())

    lo, hi = compose(frame(p_to=0.1)), compose(frame(p_to=0.9))
    assert filled(hi, DRIVER_COLOURS["mobc"]) > 3 * filled(lo, DRIVER_COLOURS["mobc"]) > 0
    calm, alarm = compose(frame(t_value=0.2)), compose(frame(t_value=0.9))
    assert filled(calm, (0, 190, 0)) > 0 and filled(calm, (0, 0, 230)) == 0
    assert filled(alarm, (0, 0, 230)) > 0  # above the threshold the bar turns red


def test_who_drove_a_frame():
    assert driver_of("manual", 1.0, 0.9) == "supervisor"
    assert driver_of("none", 0.8, None) == "mobc"
    assert driver_of("none", 0.2, 0.9) == "base"  # the recorded authority wins over P_to
    assert driver_of("none", None, 0.9) == "mobc"
    assert driver_of("none", None, None) == "base"
