"""Can a camera-only policy see a traffic light change? Lit-lamp pixels per view, by distance.

A policy that drives from the three views (MOBC) can only move off on green if some view shows
the light. This drives the expert over routes and, on every approach to a light, renders the
same world state twice, with every light forced red and then forced green (nothing else
differs), and counts the pixels that differ in each view: the lit lamp as the cameras show it,
binned by the ego's distance to the light [m]. Session 29 measured that the views show it from
4 m out and not at all within 3 m (docs/measured.md), where a car that stopped late waits blind.

    python bench/light_visibility.py [--routes s4/tiny-00,s4/tiny-01,s4/tiny-02] [--max-m 45]

Prints a table and writes ``results/light_visibility.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def lamp_pixels(routes: list[str], max_m: float) -> dict[str, dict[int, list[int]]]:
    """Per route, per 1 m distance bin (the first frame in it): differing pixels per view
    (left, middle, right) between the frame rendered with every light red and with every light
    green."""
    from sim.agents.base import make_agent
    from sim.hil.episode import run_episode
    from sim.road.network import Intersection
    from sim.world.core import observe

    real_state = Intersection.state

    def views(world, colour: str) -> list[np.ndarray]:
        Intersection.state = lambda self, key, t: colour  # the renderer asks each light
        try:
            return [v.astype(np.int16) for v in world.render().views()]
        finally:
            Intersection.state = real_state

    out: dict[str, dict[int, list[int]]] = {}
    for route in routes:
        rows: dict[int, list[int]] = {}

        def probe(world, rows=rows) -> None:
            q = observe(world).plan
            if q.light_ahead is None or not np.isfinite(q.light_distance):
                return
            d = int(np.floor(q.light_distance))
            if d > max_m or d in rows:
                return
            red, green = views(world, "red"), views(world, "green")
            rows[d] = [int(np.any(r != g, axis=2).sum()) for r, g in zip(red, green, strict=True)]

        gen = run_episode(route, make_agent("expert", seed=0), seed=0, observer=probe)
        for _ in gen:
            pass
        out[route] = dict(sorted(rows.items()))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--routes", default="s4/tiny-00,s4/tiny-01,s4/tiny-02",
                    help="comma-separated route ids (default: three tiny validation routes)")  # fmt: skip
    ap.add_argument("--max-m", type=float, default=45.0, help="farthest distance bin [m]")
    args = ap.parse_args(argv)
    routes = [r for r in args.routes.split(",") if r]
    if not routes or not args.max_m > 0:
        ap.error("give at least one route and a positive --max-m")
    res = lamp_pixels(routes, args.max_m)
    bins = sorted({d for rows in res.values() for d in rows})
    print("distance to the light [m] | " + " | ".join(f"{r} (left, middle, right)" for r in routes))
    for d in bins:
        cells = [str(tuple(res[r][d])) if d in res[r] else "-" for r in routes]
        print(f"{d:5d} | " + " | ".join(cells))
    seen = [d for d in bins if any(sum(res[r].get(d, [0])) > 0 for r in routes)]
    blind = [d for d in bins if d >= 0 and all(sum(res[r].get(d, [0])) == 0 for r in routes)]
    print(f"nearest bin where some view shows the lamp: {min(seen) if seen else None} m; "
          f"blind bins (no view, no route): {blind}")  # fmt: skip
    out = ROOT / "results" / "light_visibility.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"routes": {r: {str(d): v for d, v in rows.items()}
                                          for r, rows in res.items()},
                               "nearest_visible_m": min(seen) if seen else None,
                               "blind_m": blind}, indent=1))  # fmt: skip
    print(f"wrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
