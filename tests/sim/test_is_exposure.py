"""``bench/is_exposure.py``'s comparison: only the infractions within the share of the route the
base completed count against the base's IS."""

import importlib.util
from pathlib import Path

import numpy as np

from sim.road.routes import get_route

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("is_exposure", ROOT / "bench" / "is_exposure.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _at(route: str, frac: float, kind: str) -> dict:
    plan = get_route(route).plan
    s = frac * float(plan.s[-1])
    x, y = plan.points[int(np.searchsorted(plan.s, s))]
    return {"type": kind, "x": float(x), "y": float(y)}


def test_infractions_beyond_the_bases_stretch_do_not_count():
    r = "long-00"
    base = {"routes": [{"route": r, "rc": 40.0, "is": 0.6,
                        "infractions": [_at(r, 0.2, "collision_vehicle")]}]}  # fmt: skip
    model = {"routes": [{"route": r, "rc": 100.0, "is": 0.6 * 0.7 * 0.6, "infractions": [
        _at(r, 0.1, "red_light"), _at(r, 0.7, "collision_vehicle"),
        {"type": "route_deviation", "x": 0.0, "y": 0.0}]}]}  # fmt: skip
    out = _bench().compare(base, model)
    assert out["is_model_on_base_stretch"] == 0.7  # the red light at 10 %, not the crash at 70 %
    assert out["infractions_model_on_base_stretch"] == 1
    assert out["infractions_model"] == 2 and out["infractions_base"] == 1  # deviations: no penalty
    assert out["km_model"] > 2 * out["km_base"] and out["per_km_model"] < out["per_km_base"]
