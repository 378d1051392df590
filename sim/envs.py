"""HiL-OBC's driving world as a Gymnasium environment, ``hilobc/Drive-v0`` (issue "open").

Importing this module registers it; nothing else does::

    import gymnasium, sim.envs
    env = gymnasium.make("hilobc/Drive-v0", route="long-03", seed=0, cameras=True)

(``gymnasium.make("sim.envs:hilobc/Drive-v0", ...)`` imports it for you.)

* **Observation** (a ``Dict``):
  - ``left``, ``middle``, ``right``: the three camera views, ``Box(0, 255, (144, 256, 3),
    uint8)``, RGB (only with ``cameras=True``);
  - ``motion``: the motion state, ``(12,)`` float32 in ``sim.vocab.MOTION_FIELDS`` order
    (speed m/s, accel m/s², s m, lateral m, x, y m, heading rad, heading error rad, yaw rate
    rad/s, steer, throttle, brake);
  - ``motion_history``: the last 10 motion states, oldest first, ``(10, 12)`` float32;
  - ``targets``: the route ahead as target points 5, 10, 20 and 40 m along the desired path, in
    the ego frame, ``(forward, right)`` pairs, ``(8,)`` float32 [m];
  - ``instruction``: the current language instruction, ``Text`` (``instruction="text"``), or
    the index of its command in ``sim.agents.controller.COMMANDS``, ``Discrete(14)``
    (``instruction="id"``, for libraries without text spaces, such as Stable-Baselines3).
* **Action**: ``Box([-1, 0, 0], [1, 1, 1])``: steer, throttle, brake.
* **Reward**: route progress minus infractions: ``(RC_t - RC_{t-1}) / 100`` (so a completed
  route sums to 1), minus ``1 - p`` for each new infraction of CARLA leaderboard penalty ``p``
  (a vehicle collision costs 0.4, a layout collision 0.35, a red light 0.3). The infraction
  score's off-route term is applied by the scorer at the end and is not in the reward.
* **End**: ``terminated`` when the scorer ends the route (completed, deviated from it, or
  blocked for 60 s); ``truncated`` at its time limit or at ``max_steps``.
* **info**: ``ds``, ``rc``, ``is`` so far, ``infractions`` (the new ones of this step, as the
  scorer logs them), ``completed``, ``failure``, ``frame``, ``time`` [s].
* ``render_mode="rgb_array"``: the three views side by side above the bird's-eye view
  (``(144 + 400, 768, 3)`` uint8, RGB).

The traffic is seeded by ``seed`` (the route suite's traffic seed), and ``reset(seed=...)``
re-seeds it; the route is fixed by ``route`` (a route id such as ``long-03`` or
``s7/tiny-01``), or drawn from ``routes`` at each reset.
"""

from __future__ import annotations

import string
from dataclasses import asdict
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim.agents.controller import COMMANDS
from sim.road.routes import get_route
from sim.vocab import MOTION_FIELDS, TARGET_DISTANCES, VIEWS
from sim.world.control import Action
from sim.world.core import World, observe
from sim.world.scoring import PENALTY

ENV_ID = "hilobc/Drive-v0"
VIEW_SHAPE = (144, 256, 3)
"""(H, W, 3) of each camera view."""
HISTORY = 10
"""Motion states in ``motion_history``."""
INFRACTION_COST = {k: 1.0 - v for k, v in PENALTY.items()}
"""Reward cost of one infraction: one minus its leaderboard penalty coefficient."""
_CHARSET = string.ascii_letters + string.digits + " .,;:'-!?()/"


class DriveEnv(gym.Env):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self,
        route: str = "long-03",
        seed: int = 0,
        cameras: bool = True,
        render_mode: str | None = None,
        instruction: str = "text",
        max_steps: int | None = None,
        routes: tuple[str, ...] | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if instruction not in ("text", "id"):
            raise ValueError(f"instruction must be 'text' or 'id', got {instruction!r}")
        if max_steps is not None and max_steps < 1:
            raise ValueError("max_steps must be >= 1")
        self.routes = tuple(routes) if routes else (route,)
        for rid in self.routes:
            get_route(rid)  # an unknown id fails here, with the route suite's message
        self.route_id = self.routes[0]
        self.traffic_seed = int(seed)
        self.cameras = bool(cameras)
        self.render_mode = render_mode
        self.instruction_mode = instruction
        self.max_steps = max_steps
        n = len(MOTION_FIELDS)
        obs: dict[str, spaces.Space] = {}
        if self.cameras:
            for name in VIEWS:
                obs[name] = spaces.Box(0, 255, VIEW_SHAPE, np.uint8)
        obs["motion"] = spaces.Box(-np.inf, np.inf, (n,), np.float32)
        obs["motion_history"] = spaces.Box(-np.inf, np.inf, (HISTORY, n), np.float32)
        obs["targets"] = spaces.Box(-np.inf, np.inf, (2 * len(TARGET_DISTANCES),), np.float32)
        obs["instruction"] = (
            spaces.Text(max_length=128, min_length=0, charset=_CHARSET)
            if instruction == "text"
            else spaces.Discrete(len(COMMANDS))
        )
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(
            np.array([-1, 0, 0], np.float32), np.array([1, 1, 1], np.float32), dtype=np.float32
        )
        self.world: World | None = None
        self._rc = 0.0
        self._steps = 0
        self._last_views: tuple[np.ndarray, ...] | None = None

    # -- Gymnasium API ------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.traffic_seed = int(seed)
        route = (options or {}).get("route")
        if route is None and len(self.routes) > 1:
            route = self.routes[int(self.np_random.integers(len(self.routes)))]
        self.route_id = route or self.route_id
        self.world = World(get_route(self.route_id), seed=self.traffic_seed)
        self._rc, self._steps = 0.0, 0
        return self._observe(), self._info([])

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(3), [-1, 0, 0], [1, 1, 1])
        n_before = len(self.world.score.infractions)
        self.world.step(Action(float(a[0]), float(a[1]), float(a[2])))
        self._steps += 1
        sc = self.world.score
        new = [asdict(i) for i in sc.infractions[n_before:]]
        rc = sc.rc
        reward = (rc - self._rc) / 100.0 - sum(INFRACTION_COST.get(i["type"], 0.0) for i in new)
        self._rc = rc
        timed_out = sc.failure == "route_timeout"
        terminated = bool(self.world.done and not timed_out)
        truncated = bool(timed_out or (self.max_steps is not None and self._steps >= self.max_steps
                                       and not terminated))  # fmt: skip
        return self._observe(), float(reward), terminated, truncated, self._info(new)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self.world is None:
            return None
        import cv2

        views = self._last_views or self.world.render().views()
        top = np.concatenate([cv2.cvtColor(v, cv2.COLOR_BGR2RGB) for v in views], axis=1)
        bev = cv2.cvtColor(self.world.render_birdseye(), cv2.COLOR_BGR2RGB)
        canvas = np.zeros((top.shape[0] + bev.shape[0], top.shape[1], 3), np.uint8)
        canvas[: top.shape[0]] = top
        x0 = (top.shape[1] - bev.shape[1]) // 2
        canvas[top.shape[0] :, x0 : x0 + bev.shape[1]] = bev
        return canvas

    # -- internals ----------------------------------------------------------------------------

    def _observe(self) -> dict:
        import cv2

        assert self.world is not None
        o = observe(self.world, cameras=self.cameras, privileged=False, perception=False)
        out: dict[str, Any] = {}
        self._last_views = None
        if self.cameras and o.cameras is not None:
            self._last_views = o.cameras.views()
            for name, img in zip(VIEWS, self._last_views, strict=True):
                out[name] = np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        out["motion"] = o.motion.as_vector().astype(np.float32)
        hist = np.asarray(o.motion_history, np.float32)[-HISTORY:]
        if len(hist) < HISTORY:  # the first frames: repeat the oldest state
            pad = np.repeat(hist[:1] if len(hist) else out["motion"][None], HISTORY - len(hist), 0)
            hist = np.concatenate([pad, hist], axis=0)
        out["motion_history"] = hist
        tg = np.zeros(2 * len(TARGET_DISTANCES), np.float32)
        tg[: len(o.plan.targets)] = np.asarray(o.plan.targets, np.float32)
        out["targets"] = tg
        if self.instruction_mode == "text":
            text = "".join(c for c in o.instruction.text if c in _CHARSET)[:128]
            out["instruction"] = text
        else:
            out["instruction"] = np.int64(COMMANDS.index(o.instruction.command))
        return out

    def _info(self, new: list[dict]) -> dict:
        assert self.world is not None
        sc = self.world.score
        return {
            "ds": float(sc.ds), "rc": float(sc.rc), "is": float(sc.infraction_score),
            "infractions": new, "completed": bool(sc.completed), "failure": sc.failure,
            "frame": int(self.world.frame), "time": float(self.world.time),
            "route": self.route_id,
        }  # fmt: skip


def register() -> None:
    """Register ``hilobc/Drive-v0`` (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="sim.envs:DriveEnv")


register()
