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
  the pedals (a diagnostic of issue "learn").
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

The authority (0..1, MOBC's weight this frame) is reported per frame, so an evaluation can say
on what share of frames MOBC held control. A live human input overrides all of this
(``sim.hil.episode``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from sim.world.control import Action

FUSIONS = ("blend", "gate")
BRAKING = 0.05
"""A proposal brakes when its brake exceeds this (the training label's threshold,
``sim.vocab.BRAKE_ON``): then no throttle under ``brake_safe``."""
SAYS = 0.05
"""Authority above which MOBC's proposal counts as one 'that has a say' for ``brake_safe``."""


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
    """Gate: authority ramps between 0 and 1 over this [s] (0 = a hard switch)."""
    brake_safe: bool = False
    """The larger brake wins and no throttle while either brakes."""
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
        self.authority = 0.0
        """MOBC's weight on the last frame (0 = the base drove alone)."""

    def __call__(self, a_policy: Action, a_base: Action, p_to: float) -> Action:
        """The executed action for this frame (advances the gate's clock by ``dt``)."""
        c = self.config
        p = min(max(float(p_to), 0.0), 1.0)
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
            step = 1.0 if c.ramp_s <= 0 else self.dt / c.ramp_s
            w = self.authority + max(-step, min(step, target - self.authority))
        self._t += self.dt
        self.authority = w
        if not (c.brake_safe or c.steer_only):
            return blend(a_policy, a_base, w)
        steer = w * a_policy.steer + (1 - w) * a_base.steer
        wp = 0.0 if c.steer_only else w
        throttle = wp * a_policy.throttle + (1 - wp) * a_base.throttle
        brake = wp * a_policy.brake + (1 - wp) * a_base.brake
        if c.brake_safe:
            says = [a_base] if wp < 1.0 - 1e-9 else []
            if wp > SAYS:
                says.append(a_policy)
            brake = max([brake, *(a.brake for a in says)])
            if brake > BRAKING or any(a.brake > BRAKING for a in says):
                throttle = 0.0
        return Action.clipped(steer, throttle, brake)


__all__ = ["FUSIONS", "Arbiter", "FusionConfig", "blend", "resolve"]
