"""The route suite: 32 long, 16 short and 16 tiny seeded routes, as in LangAuto.

A route is a chain of scenario modules (see :mod:`sim.road.network`) with its planned lane sequence,
language instructions, traffic density, environmental condition and time limit. Routes are pure
functions of ``(seed, group, index)``: the fixed suite is seed 0 (ids ``long-03``); any other seed
draws a fresh suite of the same shape (ids ``s777/long-03``). Every id is accepted wherever a
route id is (:func:`get_route`).

Shape rules (checked when drawing; a draw that breaks them is redrawn from the same stream):

* long: >= 800 m, >= 3 manoeuvres, >= 2 scenario types;
* short: 250-600 m;
* tiny: <= 200 m, exactly one manoeuvre.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from sim.road.network import (
    Leg,
    Manoeuvre,
    ModuleOut,
    NetBuilder,
    Pose,
)
from sim.road.plan import RoutePlan
from sim.road.scenarios import (
    build_exit,
    build_highway,
    build_intersection,
    build_merge,
    build_roundabout,
)
from sim.world.conditions import CONDITIONS, Condition

GROUPS = {"long": 32, "short": 16, "tiny": 16}
GROUP_CODE = {"long": 1, "short": 2, "tiny": 3}
TIME_PER_M = 0.8
"""Time limit slope [s/m] (limit = 0.8 s/m x length + 5 s)."""
TIME_BASE = 5.0

# ASCII digits only: ``\d`` would also match other scripts' digits ('tiny-٠٠' == 'tiny-00').
_ID = re.compile(r"^(?:s(?P<seed>[0-9]+)/)?(?P<group>long|short|tiny)-(?P<idx>[0-9]{2})$")


@dataclass(frozen=True)
class ModuleSpec:
    """One module of a route: its kind and parameters (JSON-friendly)."""

    kind: str
    params: tuple[tuple[str, object], ...] = ()

    def get(self, key: str, default: object = None) -> object:
        return dict(self.params).get(key, default)


@dataclass(frozen=True)
class Instruction:
    """A language instruction issued when the ego's route progress reaches ``s``."""

    s: float
    """Route position where it is issued [m]."""
    text: str
    command: str
    """The high-level command it corresponds to."""
    manoeuvre_s: float
    """Route position of the manoeuvre it announces [m] (equals ``s`` for 'follow the road')."""


@dataclass(frozen=True)
class RouteSpec:
    """The seeded description of a route; :func:`build` turns it into a drivable network."""

    id: str
    group: str
    seed: int
    index: int
    modules: tuple[ModuleSpec, ...]
    start_link: str
    start_lane: int
    condition: Condition
    density: float
    """Background traffic density [vehicles per km per lane] on highway roads (urban: x0.6)."""
    light_offsets: tuple[float, ...]


@dataclass
class BuiltRoute:
    """A route's network, plan and instructions, ready for a :class:`sim.world.core.World`."""

    spec: RouteSpec
    builder: NetBuilder
    legs: list[Leg]
    manoeuvres: list[Manoeuvre]
    plan: RoutePlan
    instructions: list[Instruction]
    scenarios: list[str]
    start: Pose = field(default_factory=lambda: Pose(0.0, 0.0, 0.0))

    @property
    def id(self) -> str:
        return self.spec.id

    @property
    def length(self) -> float:
        return self.plan.length

    @property
    def time_limit(self) -> float:
        """0.8 s/m x length + 5 s."""
        return TIME_PER_M * self.plan.length + TIME_BASE

    @property
    def n_manoeuvres(self) -> int:
        return sum(1 for m in self.manoeuvres if m.counts)

    def summary(self) -> dict:
        """The fields ``hilobc routes`` lists."""
        return {
            "id": self.id,
            "group": self.spec.group,
            "scenarios": sorted(set(self.scenarios)),
            "length_m": round(self.length, 1),
            "time_limit_s": round(self.time_limit, 1),
            "condition": self.spec.condition.name,
            "density": round(self.spec.density, 1),
            "instructions": len(self.instructions),
            "manoeuvres": self.n_manoeuvres,
        }


def route_id(seed: int, group: str, index: int) -> str:
    base = f"{group}-{index:02d}"
    return base if seed == 0 else f"s{seed}/{base}"


def parse_route_id(rid: str) -> tuple[int, str, int]:
    """``(seed, group, index)`` of a route id; raises ``KeyError`` with a helpful message."""
    m = _ID.match(rid.strip())
    if not m:
        raise KeyError(
            f"unknown route {rid!r}: ids look like 'long-03', 'short-00', 'tiny-15' or, for a "
            "suite drawn from another seed, 's777/long-03'"
        )
    seed = int(m.group("seed") or 0)
    group, idx = m.group("group"), int(m.group("idx"))
    if idx >= GROUPS[group]:
        raise KeyError(
            f"unknown route {rid!r}: group {group!r} has routes 00..{GROUPS[group] - 1:02d}"
        )
    return seed, group, idx


# ---------------------------------------------------------------------------- drawing specs


def _draw_modules(rng: np.random.Generator, group: str) -> tuple[str, int, list[ModuleSpec]]:
    if group == "tiny":
        kind = ["intersection", "roundabout", "highway"][int(rng.integers(3))]
        if kind == "intersection":
            mods = [
                ModuleSpec(
                    "intersection",
                    (("turn", str(rng.choice(["left", "right"]))), ("compact", True)),
                )
            ]
            return "U", 0, mods
        if kind == "roundabout":
            mods = [
                ModuleSpec("roundabout", (("exit", int(rng.integers(1, 4))), ("compact", True)))
            ]
            return "U", 0, mods
        lane = int(rng.integers(3))
        c = -1 if lane == 2 else (1 if lane == 0 else int(rng.choice([-1, 1])))
        return "H", lane, [ModuleSpec("highway", (("length", 180.0), ("changes", (c,))))]
    n_target = {"long": int(rng.integers(4, 6)), "short": int(rng.integers(1, 3))}[group]
    link = "H" if rng.random() < 0.5 else "U"
    lane = int(rng.integers(3))
    mods: list[ModuleSpec] = []
    start_link = link
    for _ in range(n_target):
        if link == "H":
            kind = str(rng.choice(["highway", "exit", "exit"]))
            if kind == "highway":
                n_ch = int(rng.integers(1, 3))
                changes = tuple(int(rng.choice([-1, 1])) for _ in range(n_ch))
                length = float(rng.uniform(240.0, 420.0))
                mods.append(
                    ModuleSpec("highway", (("length", round(length, 1)), ("changes", changes)))
                )
            else:
                take = bool(rng.random() < 0.8)
                mods.append(ModuleSpec("exit", (("take", take),)))
                link = "U" if take else "H"
        else:
            kind = str(rng.choice(["roundabout", "intersection", "merge"], p=[0.35, 0.4, 0.25]))
            if kind == "roundabout":
                mods.append(ModuleSpec("roundabout", (("exit", int(rng.integers(1, 4))),)))
            elif kind == "intersection":
                turn = str(rng.choice(["left", "right", "straight"], p=[0.4, 0.4, 0.2]))
                mods.append(ModuleSpec("intersection", (("turn", turn),)))
            else:
                mods.append(
                    ModuleSpec("merge", (("length", round(float(rng.uniform(300, 380)), 1)),))
                )
                link = "H"
    return start_link, lane, mods


def draw_spec(seed: int, group: str, index: int, attempt: int = 0) -> RouteSpec:
    """Draw the spec of one route from its own seeded stream."""
    rng = np.random.default_rng([seed, GROUP_CODE[group], index, attempt])
    start_link, lane, mods = _draw_modules(rng, group)
    cond = CONDITIONS[(index * 7 + seed * 3 + GROUP_CODE[group]) % len(CONDITIONS)]
    density = float(rng.uniform(14.0, 26.0))
    offsets = tuple(float(x) for x in rng.uniform(0.0, 36.0, size=len(mods)))
    return RouteSpec(
        id=route_id(seed, group, index),
        group=group,
        seed=seed,
        index=index,
        modules=tuple(mods),
        start_link=start_link,
        start_lane=lane,
        condition=cond,
        density=density,
        light_offsets=offsets,
    )


def build(spec: RouteSpec) -> BuiltRoute:
    """Lay out the modules of ``spec`` into one network, and plan the route."""
    nb = NetBuilder()
    pose = Pose(0.0, 0.0, 0.0)
    node = "start"
    lane = spec.start_lane
    legs: list[Leg] = []
    mans: list[Manoeuvre] = []
    scenarios: list[str] = []
    for k, m in enumerate(spec.modules):
        compact = bool(m.get("compact", False))
        out: ModuleOut
        if m.kind == "highway":
            out = build_highway(
                nb, k, pose, node, lane, float(m.get("length")), list(m.get("changes"))
            )
        elif m.kind == "exit":
            out = build_exit(nb, k, pose, node, lane, bool(m.get("take")), compact)
        elif m.kind == "merge":
            out = build_merge(nb, k, pose, node, float(m.get("length", 300.0)), compact)
        elif m.kind == "roundabout":
            out = build_roundabout(nb, k, pose, node, int(m.get("exit")), compact)
        elif m.kind == "intersection":
            out = build_intersection(
                nb, k, pose, node, str(m.get("turn")), spec.light_offsets[k], compact
            )
        else:
            raise ValueError(f"unknown module kind {m.kind!r}")
        base = len(legs)
        legs.extend(out.legs)
        mans.extend(
            Manoeuvre(mn.kind, mn.leg + base, mn.lon, mn.text, mn.command, mn.counts)
            for mn in out.manoeuvres
        )
        scenarios.append(out.scenario)
        pose, node, lane = out.exit_pose, out.exit_node, out.exit_lane
    plan = RoutePlan(nb.net, legs)
    instructions = _instructions(plan, legs, mans)
    return BuiltRoute(spec, nb, legs, mans, plan, instructions, scenarios)


def _instructions(plan: RoutePlan, legs: list[Leg], mans: list[Manoeuvre]) -> list[Instruction]:
    """Announce each manoeuvre ahead of it (100 m on highways, 60 m in town, never before the
    previous manoeuvre's position) and say 'follow the road' once it is done (10 m into the leg
    after it), unless the next announcement comes first."""
    announce: list[Instruction] = []
    done_at: list[float] = []
    prev_m = 0.0
    for m in mans:
        s_m = float(plan.leg_s0[m.leg]) + (m.lon - legs[m.leg].lon0)
        lead = (
            100.0
            if m.kind in ("lane_left", "lane_right", "take_exit", "merge", "pass_exit")
            else 60.0
        )
        s_issue = min(max(0.0, s_m - lead, prev_m), s_m)
        announce.append(Instruction(round(s_issue, 1), m.text, m.command, round(s_m, 1)))
        end_leg = min(
            m.leg + (2 if m.kind.startswith(("turn", "straight", "roundabout")) else 1),
            len(legs) - 1,
        )
        done_at.append(float(plan.leg_s0[end_leg]) + 10.0)
        prev_m = s_m
    out: list[Instruction] = []
    if not announce or announce[0].s > 0.0:
        out.append(Instruction(0.0, "follow the road", "keep_lane", 0.0))
    for k, ins in enumerate(announce):
        out.append(ins)
        nxt = announce[k + 1].s if k + 1 < len(announce) else plan.length - 5.0
        if ins.s < done_at[k] < nxt:
            out.append(
                Instruction(
                    round(done_at[k], 1), "follow the road", "keep_lane", round(done_at[k], 1)
                )
            )
    return out


def _overlaps(r: BuiltRoute, cell: float = 12.0) -> bool:
    """Whether two non-adjacent modules' roads come within about a cell of each other (a
    chained route that loops back onto itself would make roads cross without a junction)."""
    occupied: dict[tuple[int, int], set[int]] = {}
    for (_a, b), lanes in ((ab, r.builder.net.graph[ab[0]][ab[1]]) for ab in r.builder.road_kind):
        m = re.match(r"m(\d+)", b)
        k = int(m.group(1)) if m else 0
        for lane in lanes:
            for s in np.arange(0.0, lane.length, cell / 2):
                x, y = lane.position(float(s), 0.0)
                occupied.setdefault((int(x // cell), int(y // cell)), set()).add(k)
    for (cx, cy), mods in occupied.items():
        near = set(mods)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                near |= occupied.get((cx + dx, cy + dy), set())
        if max(near) - min(near) > 1:
            return True
    return False


def _valid(r: BuiltRoute) -> bool:
    g, L = r.spec.group, r.length
    if _overlaps(r):
        return False
    if g == "long":
        return 800.0 <= L <= 1400.0 and r.n_manoeuvres >= 3 and len(set(r.scenarios)) >= 2
    if g == "short":
        return 250.0 <= L <= 600.0 and r.n_manoeuvres >= 1
    return L <= 200.0 and r.n_manoeuvres == 1


@lru_cache(maxsize=256)
def _spec_cached(seed: int, group: str, index: int) -> RouteSpec:
    for attempt in range(200):
        spec = draw_spec(seed, group, index, attempt)
        if _valid(build(spec)):
            return spec
    raise RuntimeError(f"could not draw a valid {group} route for seed {seed} index {index}")


def get_spec(rid: str) -> RouteSpec:
    """The spec of route ``rid`` (raises ``KeyError`` for unknown ids)."""
    seed, group, idx = parse_route_id(rid)
    return _spec_cached(seed, group, idx)


def get_route(rid: str) -> BuiltRoute:
    """Build route ``rid`` (a fresh network each call: worlds mutate nothing in it, but keep
    each world's objects its own)."""
    return build(get_spec(rid))


def suite_ids(seed: int = 0, groups: tuple[str, ...] = ("long", "short", "tiny")) -> list[str]:
    """All route ids of a suite."""
    return [route_id(seed, g, i) for g in groups for i in range(GROUPS[g])]


__all__ = [
    "BuiltRoute",
    "Instruction",
    "RouteSpec",
    "build",
    "get_route",
    "get_spec",
    "suite_ids",
    "math",
]
