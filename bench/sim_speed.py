"""Simulator speed: raw highway-env step() vs our world step, without and with the 3 cameras.

Same traffic sizes (10, 30, 50 vehicles) and seeds for all three. Prints medians [ms/step]
and the ratio with cameras / raw, and writes results/sim_speed.json.

Run: .venv/bin/python bench/sim_speed.py [--steps 300]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np

from sim.agents import make_agent
from sim.road.routes import ModuleSpec, RouteSpec, build
from sim.world.conditions import condition_by_name
from sim.world.control import (
    HIGHWAY_ENV_ACCEL_RANGE,
    HIGHWAY_ENV_STEER_RANGE,
    Action,
    to_highway_env,
)
from sim.world.core import World, WorldConfig, observe


def raw_highway_env(n: int, steps: int, seed: int) -> list[float]:
    env = gym.make(
        "highway-v0",
        disable_env_checker=True,
        config={
            "lanes_count": 3,
            "vehicles_count": n,
            "duration": 10_000,
            "simulation_frequency": 15,
            "policy_frequency": 15,
            "action": {
                "type": "ContinuousAction",
                "acceleration_range": HIGHWAY_ENV_ACCEL_RANGE,
                "steering_range": HIGHWAY_ENV_STEER_RANGE,
            },
        },
    )
    env.reset(seed=seed)
    a = to_highway_env(Action(0.0, 0.0, 0.0))
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        times.append(time.perf_counter() - t)
        if term or trunc:
            env.reset(seed=seed)
    env.close()
    return times


def _bench_route() -> object:
    spec = RouteSpec(
        id="bench-highway",
        group="long",
        seed=0,
        index=0,
        modules=(ModuleSpec("highway", (("length", 2400.0), ("changes", (0,)))),),
        start_link="H",
        start_lane=1,
        condition=condition_by_name("ClearNoon"),
        density=200.0,  # saturate: the count is set by max_vehicles
        light_offsets=(0.0,),
    )
    return build(spec)


def ours(n: int, steps: int, seed: int, cameras: bool) -> tuple[list[float], float]:
    route = _bench_route()
    w = World(route, seed=seed, config=WorldConfig(max_vehicles=n, traffic_radius=450.0))
    expert = make_agent("expert")
    expert.reset(route)
    if cameras:
        w.render()  # build the ground texture outside the timing
    times, counts = [], []
    for _ in range(steps):
        counts.append(len(w.background()))
        a = expert.act(observe(w, privileged=True))
        t = time.perf_counter()
        w.step(a)
        if cameras:
            w.render()
        times.append(time.perf_counter() - t)
        if w.done:
            w.reset()
    return times, float(np.mean(counts))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/sim_speed.json")
    args = ap.parse_args()
    rows = []
    print(
        f"{'vehicles':>8} {'(ours)':>7} {'raw ms':>8} {'world ms':>9} {'+cams ms':>9} {'cams/raw':>9}"
    )
    for n in (10, 30, 50):
        raw = statistics.median(raw_highway_env(n, args.steps, args.seed)) * 1e3
        t_nocam, count = ours(n, args.steps, args.seed, False)
        t_cam, _ = ours(n, args.steps, args.seed, True)
        nocam = statistics.median(t_nocam) * 1e3
        cam = statistics.median(t_cam) * 1e3
        rows.append(
            {
                "vehicles": n,
                "world_mean_vehicles": round(count, 1),
                "raw_ms": round(raw, 3),
                "world_ms": round(nocam, 3),
                "world_cameras_ms": round(cam, 3),
                "ratio_cameras_vs_raw": round(cam / raw, 3),
            }
        )
        print(f"{n:>8} {count:>7.1f} {raw:>8.2f} {nocam:>9.2f} {cam:>9.2f} {cam / raw:>9.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "bench": "sim_speed",
                "steps": args.steps,
                "machine": platform.processor() or platform.machine(),
                "numpy": np.__version__,
                "rows": rows,
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
