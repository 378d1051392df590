"""Steering-noise injection for collecting expert data (DART, Laskey et al. 2017; the
perturbations of CIL, Codevilla et al. 2018).

Why: expert drives stay on the desired path, so D_Init never shows the car off-centre and the
expert's correction from there. A policy cloned from it has never seen how to recover, and in
closed loop its small errors compound (we measured it: a pi_0 trained on clean drives left the
road of ``tiny-01`` within 2 s). With noise injection the *executed* steer is perturbed now
and then, the car drifts, and the expert, which keeps acting on the state it is in, shows the
recovery. The expert's own action (``a_base``) is the label; the perturbation is never one.

A perturbation is a triangular steer impulse (rises to its peak and back): events start at
``rate`` per second, last ``duration_s`` (uniform), with a peak of ``amplitude`` times a uniform
factor in [0.5, 1] and a random sign. Deterministic per seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.world.control import Action


@dataclass
class SteerNoise:
    """Triangular steer perturbations (see the module docstring)."""

    amplitude: float = 0.15
    """Peak steer perturbation, in steer units ([-1, 1]; 0.15 is 0.09 rad at the wheels)."""
    rate: float = 0.2
    """Perturbation events per second (while none is running)."""
    duration_s: tuple[float, float] = (0.5, 1.5)
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)
    _event: tuple[float, float, float] | None = field(init=False, default=None, repr=False)
    """(start time [s], duration [s], signed peak) of the running event."""

    def __post_init__(self) -> None:
        if not 0.0 < self.amplitude <= 1.0:
            raise ValueError("noise amplitude must be in (0, 1]")
        if self.rate < 0.0:
            raise ValueError("noise rate must be >= 0")
        lo, hi = self.duration_s
        if not 0.0 < lo <= hi:
            raise ValueError("noise duration_s must be (lo, hi) with 0 < lo <= hi")
        self.reset(self.seed)

    def reset(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(self.seed if seed is None else seed)
        self._event = None

    def offset(self, t: float, dt: float) -> float:
        """The steer perturbation at time ``t`` [s] of a step of ``dt`` [s]."""
        if self._event is not None and t >= self._event[0] + self._event[1]:
            self._event = None
        if self._event is None:
            if self._rng.random() >= self.rate * dt:
                return 0.0
            dur = float(self._rng.uniform(*self.duration_s))
            peak = self.amplitude * float(self._rng.uniform(0.5, 1.0))
            self._event = (t, dur, peak if self._rng.random() < 0.5 else -peak)
        t0, dur, peak = self._event
        u = (t - t0) / dur  # 0 -> 1 over the event
        return peak * (1.0 - abs(2.0 * u - 1.0))

    def __call__(self, action: Action, t: float, dt: float) -> Action:
        """``action`` with its steer perturbed (throttle and brake unchanged)."""
        off = self.offset(t, dt)
        if off == 0.0:
            return action
        return Action.clipped(action.steer + off, action.throttle, action.brake)
