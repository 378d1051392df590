"""Arbitration between the base agent and MOBC's learned human policy: who drives each frame.

* ``blend`` is the paper's eq. 4 exactly: ``a = P_to * a_policy + (1 - P_to) * a_base`` on every
  channel, every frame. MOBC then has partial authority everywhere and full authority nowhere:
  pedals average (a half brake against a base on the throttle is no braking at all) and steering
  lands between "straight" and "turn".
* ``gate`` (beyond the paper): MOBC takes the wheel when P_to rises above ``tau_on`` and keeps
  it until P_to falls below ``tau_off`` (hysteresis), for at least ``dwell_s`` once it took it;
  its authority ramps 0 -> 1 (and back) over ``ramp_s`` so control changes hands without a jolt.
  Between the two the base agent drives alone.
* ``brake_safe`` (either mode): the brake is the larger of the two proposals that have a say
  this frame, and there is no throttle while either brakes: a blend never averages a brake away.
* ``steer_only`` (either mode): MOBC's authority applies to the steering only; the base keeps
  the pedals (a diagnostic of issue "learn"). With ``brake_safe`` too, MOBC's brake still counts
  (the larger brake wins, no throttle while it brakes) on frames where it holds the steering:
  the base keeps the throttle, and MOBC can stop for what lies on the course it steers.
* ``tau_share`` (gate): the thresholds are chosen per model, on held-out data. Training raises
  ``tau_on`` (never lowers it) until at most this share of the held-out *ordinary* frames (no
  takeover near) would hand MOBC the wheel, moves ``tau_off`` with it, and stores the chosen
  pair in the model's manifest (``trainer.calibration.gate_for_share``). A session given a
  setting with a ``tau_share`` then drives each model with the thresholds it chose under that
  share (:func:`resolve`), so a weak takeover predictor cannot buy MOBC a large share of frames
  nobody needed it on.
* ``agree_steer`` (gate): once P_to has fallen below ``tau_off``, MOBC hands back only when the
  base's steering is within this of its own, or after ``max_hold_s``. A takeover ends when the
  situation looks resolved, which is often half-way through a manoeuvre the base had missed
  (an exit begun from the wrong lane): a base that would steer back into its old lane must not
  get the wheel there. The supervisor's release rule asks the same of the base's pedals.
* ``side_yield`` (either mode): the base's steering wins on any frame where the car's own
  perception (``sim.sensors.perception``, what the base agents see, not the simulator) has a
  vehicle beside the ego or closing from behind on one side (:func:`beside`, the window of the
  modular agents' gap check) and MOBC would steer toward that side by more than this, compared
  with the base. The gate sees P_to and the two actions, not the traffic: replayed, strong +
  strong-opt's side collisions were MOBC keeping its course while strong steered away from a
  car alongside (an aborted lane change, an evasive turn). The steering weight drops to 0 at
  once on such a frame and ramps back over ``ramp_s`` after it.

The authority (0..1, MOBC's weight on the steering this frame; its pedal weight differs only on
a ``side_yield`` frame outside ``steer_only``) is reported per frame, so an evaluation can say
on what share of frames MOBC held control. A live human input overrides all of this
(``sim.hil.episode``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

from sim.world.control import Action

if TYPE_CHECKING:
    from sim.world.core import MotionState

FUSIONS = ("blend", "gate")
BRAKING = 0.05
"""A proposal brakes when its brake exceeds this (the training label's threshold,
``sim.vocab.BRAKE_ON``): then no throttle under ``brake_safe``."""
SAYS = 0.05
"""Authority above which MOBC's proposal counts as one 'that has a say' for ``brake_safe``."""
SIDE_LAT = (0.8, 4.5)
"""A vehicle is beside the ego when its centre is this far to one side [m] (ego frame): from
overlapping the ego's lane to the middle of the next one."""
SIDE_AHEAD = 8.0
"""... and at most this far ahead of the ego's centre [m]"""
SIDE_BEHIND = 8.0
"""... and at most this far behind it [m], plus :data:`SIDE_CLOSING_S` of its closing speed
(``sim.agents.controller``'s gap check uses the same window)."""
SIDE_CLOSING_S = 2.5
"""[s]"""


@dataclass(frozen=True)
class FusionConfig:
    """How base and MOBC share control. Validated on construction."""

    mode: str = "blend"
    """'blend' (eq. 4) or 'gate' (module docstring)."""
    tau_on: float = 0.5
    """Gate: MOBC takes control when P_to rises above this."""
    tau_off: float = 0.3
    """Gate: and hands it back when P_to falls below this (<= ``tau_on``)."""
    dwell_s: float = 1.0
    """Gate: once MOBC has control it keeps it at least this long [s]."""
    ramp_s: float = 0.2
    """Gate: authority ramps between 0 and 1 over this [s] (0 = a hard switch); either mode:
    the steering weight ramps back over it after a ``side_yield`` frame."""
    brake_safe: bool = False
    """The larger brake wins and no throttle while either brakes (with ``steer_only``: MOBC's
    brake counts while it holds the steering)."""
    steer_only: bool = False
    """MOBC's authority on the steering only; the base keeps the pedals."""
    tau_share: float | None = None
    """Gate: the largest share (0..1) of held-out ordinary frames above ``tau_on``; training
    chooses the thresholds per model (module docstring). None: the thresholds as given."""
    agree_steer: float | None = None
    """Gate: hand back only when |base steer - MOBC steer| is at most this (steer units, 0..2;
    module docstring). None: P_to alone decides."""
    max_hold_s: float = 5.0
    """Gate with ``agree_steer``: hand back anyway this long after P_to fell below ``tau_off``
    [s], so a base that never agrees does not leave MOBC driving the rest of the route."""
    side_yield: float | None = None
    """The base's steering wins while a perceived vehicle is beside the ego on the side MOBC
    would steer toward by more than this, compared with the base (steer units, 0..2; module
    docstring). None: off."""

    def __post_init__(self) -> None:
        if self.mode not in FUSIONS:
            raise ValueError(f"fusion must be one of {', '.join(FUSIONS)}, got {self.mode!r}")
        for k in ("tau_on", "tau_off", "dwell_s", "ramp_s", "max_hold_s"):
            v = getattr(self, k)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{k} must be a finite number, got {v!r}")
        if not (0.0 <= self.tau_off <= self.tau_on <= 1.0):
            raise ValueError("need 0 <= tau_off <= tau_on <= 1")
        if self.dwell_s < 0 or self.ramp_s < 0 or self.dwell_s > 60 or self.ramp_s > 10:
            raise ValueError("dwell_s must be in [0, 60] and ramp_s in [0, 10] seconds")
        if self.tau_share is not None:
            v = self.tau_share
            if not isinstance(v, int | float) or isinstance(v, bool) or not 0.0 < v < 1.0:
                raise ValueError(f"tau_share must be a number in (0, 1), got {v!r}")
            if self.mode != "gate":
                raise ValueError("tau_share chooses the gate's thresholds: it needs mode 'gate'")
        if not 0.0 <= self.max_hold_s <= 60.0:
            raise ValueError(f"max_hold_s must be in [0, 60] seconds, got {self.max_hold_s!r}")
        if self.side_yield is not None:
            v = self.side_yield
            if not isinstance(v, int | float) or isinstance(v, bool) or not 0.0 <= v <= 2.0:
                raise ValueError(f"side_yield must be a number in [0, 2], got {v!r}")
        if self.agree_steer is not None:
            v = self.agree_steer
            if not isinstance(v, int | float) or isinstance(v, bool) or not 0.0 < v <= 2.0:
                raise ValueError(f"agree_steer must be a number in (0, 2], got {v!r}")
            if self.mode != "gate":
                raise ValueError(
                    "agree_steer is a hand-back rule of the gate: it needs mode 'gate'"
                )

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict | None) -> FusionConfig:
        """From :meth:`to_json` output (a manifest's ``fusion``); unknown keys are refused."""
        if not d:
            return cls()
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown fusion settings: {', '.join(sorted(unknown))}")
        return cls(**d)

    def describe(self) -> str:
        s = self.mode
        if self.mode == "gate":
            s += f" (on {self.tau_on:.3g}, off {self.tau_off:.3g}, dwell {self.dwell_s:g} s"
            s += f", share {self.tau_share:g}" if self.tau_share is not None else ""
            s += (
                f", hand back on steer within {self.agree_steer:g} or after {self.max_hold_s:g} s)"
                if self.agree_steer is not None
                else ")"
            )
        if self.side_yield is not None:
            s += f" + side yield {self.side_yield:g}"
        if self.brake_safe:
            s += " + brake-safe"
        if self.steer_only:
            s += " (steer only)"
        return s


def resolve(given: FusionConfig | None, own: FusionConfig | None) -> FusionConfig | None:
    """The arbitration a model drives under: ``given`` (a session's, a round's, ``--fusion``) when
    there is one, else the model's ``own`` (its manifest). One exception: a given ``tau_share``
    asks for the thresholds each model chose under it, so a model whose own gate was chosen with
    the same share and mode keeps its own. A model without one (pi_0) drives under ``given``."""
    if given is None:
        return own
    if (
        given.tau_share is not None
        and own is not None
        and own.mode == given.mode
        and own.tau_share == given.tau_share
    ):
        return own
    return given


def blend(a_policy: Action, a_base: Action, p_to: float) -> Action:
    """Eq. 4: ``P_to * a_policy + (1 - P_to) * a_base``, per channel (brake included)."""
    p = min(max(p_to, 0.0), 1.0)
    return Action.clipped(
        p * a_policy.steer + (1 - p) * a_base.steer,
        p * a_policy.throttle + (1 - p) * a_base.throttle,
        p * a_policy.brake + (1 - p) * a_base.brake,
    )


def beside(perception, motion: MotionState) -> tuple[bool, bool]:
    """(left, right): whether ``perception`` (``sim.sensors.perception.Perception``) has a
    vehicle beside the ego, or closing on it from behind, on that side (ego frame; "right" is
    the side a positive steer turns toward). The other car's heading is not read: an oncoming
    or crossing car inside the window counts too, which errs toward the base's steering."""
    left = right = False
    if perception is None:
        return left, right
    c, s = math.cos(motion.heading), math.sin(motion.heading)
    for o in perception.objects:
        dx, dy = o.x - motion.x, o.y - motion.y
        lon, lat = c * dx + s * dy, -s * dx + c * dy
        if not SIDE_LAT[0] < abs(lat) < SIDE_LAT[1]:
            continue
        closing = max(o.speed - motion.speed, 0.0)
        if -(SIDE_BEHIND + SIDE_CLOSING_S * closing) < lon < SIDE_AHEAD:
            if lat > 0:
                right = True
            else:
                left = True
    return left, right


class Arbiter:
    """Stateful arbitration for one episode (the gate's hysteresis, dwell and ramp)."""

    def __init__(self, config: FusionConfig | None = None, dt: float = 1 / 15) -> None:
        self.config = config or FusionConfig()
        self.dt = dt
        self.reset()

    def reset(self) -> None:
        self._on = False
        self._since = -math.inf
        self._low_since: float | None = None
        self._t = 0.0
        self._w = 0.0  # the gate's (or blend's) weight, before a side yield
        self._yield = 1.0  # 0 on a side-yield frame, ramping back to 1 after it
        self.authority = 0.0
        """MOBC's weight on the steering on the last frame (0 = the base steered alone)."""
        self.yielded = False
        """Whether ``side_yield`` gave the base the steering MOBC held on the last frame."""

    def __call__(
        self,
        a_policy: Action,
        a_base: Action,
        p_to: float,
        beside: tuple[bool, bool] = (False, False),
    ) -> Action:
        """The executed action for this frame (advances the gate's clock by ``dt``);
        ``beside`` is :func:`beside` of this frame, which ``side_yield`` reads."""
        c = self.config
        p = min(max(float(p_to), 0.0), 1.0)
        step = 1.0 if c.ramp_s <= 0 else self.dt / c.ramp_s  # the ramp's change per frame
        if c.mode == "blend":
            w = p
        else:
            if not self._on and p > c.tau_on:
                self._on, self._since = True, self._t
            elif self._on and p < c.tau_off and self._t - self._since >= c.dwell_s - 1e-9:
                if self._low_since is None:
                    self._low_since = self._t
                if (
                    c.agree_steer is None
                    or abs(a_base.steer - a_policy.steer) <= c.agree_steer
                    or self._t - self._low_since >= c.max_hold_s - 1e-9
                ):
                    self._on, self._low_since = False, None
            elif self._on:
                self._low_since = None  # P_to rose again: the hold clock restarts
            target = 1.0 if self._on else 0.0
            w = self._w + max(-step, min(step, target - self._w))
        self._t += self.dt
        self._w = w
        ws, self.yielded = w, False
        if c.side_yield is not None:
            toward = a_policy.steer - a_base.steer  # > 0: MOBC steers further right
            if (beside[1] and toward > c.side_yield) or (beside[0] and -toward > c.side_yield):
                self._yield = 0.0
                self.yielded = w > 0.0
            else:
                self._yield = min(1.0, self._yield + step)
            ws = w * self._yield
        self.authority = ws
        if not (c.brake_safe or c.steer_only or ws != w):
            return blend(a_policy, a_base, w)
        steer = ws * a_policy.steer + (1 - ws) * a_base.steer
        wp = 0.0 if c.steer_only else w
        throttle = wp * a_policy.throttle + (1 - wp) * a_base.throttle
        brake = wp * a_policy.brake + (1 - wp) * a_base.brake
        if c.brake_safe:
            says = [a_base] if wp < 1.0 - 1e-9 else []
            # Under steer_only MOBC has a say while it holds the steering: its brake still
            # counts, so it can stop for what lies on the course it steers (strong brakes late).
            if (ws if c.steer_only else wp) > SAYS:
                says.append(a_policy)
            brake = max([brake, *(a.brake for a in says)])
            if brake > BRAKING or any(a.brake > BRAKING for a in says):
                throttle = 0.0
        return Action.clipped(steer, throttle, brake)


__all__ = ["FUSIONS", "Arbiter", "FusionConfig", "beside", "blend", "resolve"]
