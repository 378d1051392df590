"""``bench/light_visibility.py``: the lit lamp as the cameras show it. Where the expert stands at
a red light (6 m short of it), a camera-only policy can see it turn green (within 3 m no view
does, measured in session 29: the bench reports those bins)."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    p = ROOT / "bench" / "light_visibility.py"
    spec = importlib.util.spec_from_file_location("light_visibility", p)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_lamp_is_seen_where_the_expert_stops():
    rows = _bench().lamp_pixels(["s4/tiny-01"], max_m=12.0)["s4/tiny-01"]
    assert set(range(0, 13)) <= set(rows), sorted(rows)
    for d in range(6, 13):  # the expert stands 6 m short: the middle view shows the lamp
        assert rows[d][1] > 50, (d, rows[d])
