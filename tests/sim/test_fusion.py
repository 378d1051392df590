"""Arbitration (sim.hil.fusion): eq. 4 exactly, the gate's hysteresis, dwell and ramp, the
brake-safe variant and steer-only, and the share of frames MOBC holds control."""

import math

import pytest

from sim.hil.episode import EpisodeSession, blend
from sim.hil.fusion import Arbiter, FusionConfig, beside
from sim.world.control import Action
from tests.sim.helpers import EMPTY

POL = Action(0.6, 0.0, 0.5)  # MOBC: steer right, brake
BASE = Action(-0.2, 0.8, 0.0)  # base: steer left, throttle


@pytest.mark.parametrize("p", [0.0, 0.2, 0.5, 1.0])
def test_blend_is_eq4_exactly(p):
    a = Arbiter(FusionConfig("blend"))(POL, BASE, p)
    assert a == blend(POL, BASE, p)
    assert a.steer == pytest.approx(p * 0.6 + (1 - p) * -0.2)
    assert a.brake == pytest.approx(p * 0.5)


def test_gate_hysteresis_dwell_and_ramp():
    cfg = FusionConfig("gate", tau_on=0.6, tau_off=0.3, dwell_s=1.0, ramp_s=0.0)
    arb = Arbiter(cfg, dt=0.1)
    assert arb(POL, BASE, 0.55) == BASE and arb.authority == 0.0  # below tau_on: base alone
    assert arb(POL, BASE, 0.65) == POL and arb.authority == 1.0  # above: MOBC alone
    # Between the thresholds it keeps control; below tau_off it still holds until the dwell.
    assert arb(POL, BASE, 0.45) == POL
    held = [arb(POL, BASE, 0.1) == POL for _ in range(12)]
    assert held[:7] == [True] * 7, "released before the 1 s dwell"
    assert not held[-1], "never released below tau_off"
    assert arb.authority == 0.0


def test_gate_ramps_authority():
    arb = Arbiter(FusionConfig("gate", tau_on=0.5, tau_off=0.3, ramp_s=0.2), dt=0.05)
    ws = []
    for _ in range(6):
        arb(POL, BASE, 0.9)
        ws.append(arb.authority)
    assert ws[:4] == pytest.approx([0.25, 0.5, 0.75, 1.0]) and ws[-1] == 1.0


def test_brake_safe_never_averages_a_brake_away():
    plain = Arbiter(FusionConfig("blend"))(POL, BASE, 0.3)
    safe = Arbiter(FusionConfig("blend", brake_safe=True))(POL, BASE, 0.3)
    assert plain.throttle > 0.5 and plain.brake < 0.2  # the blend: almost no braking
    assert safe.brake == pytest.approx(0.5) and safe.throttle == 0.0
    # With the gate off, MOBC has no say: its brake does not count.
    off = Arbiter(FusionConfig("gate", brake_safe=True))(POL, BASE, 0.1)
    assert off == BASE


def test_steer_only_keeps_the_base_pedals():
    a = Arbiter(FusionConfig("gate", steer_only=True, ramp_s=0.0))(POL, BASE, 0.9)
    assert a.steer == pytest.approx(0.6) and a.throttle == pytest.approx(0.8) and a.brake == 0.0


def test_agree_steer_holds_until_the_base_would_steer_alike():
    cfg = FusionConfig("gate", tau_on=0.5, tau_off=0.3, dwell_s=0.0, ramp_s=0.0,
                       agree_steer=0.25, max_hold_s=1.0)  # fmt: skip
    arb = Arbiter(cfg, dt=0.1)
    assert arb(POL, BASE, 0.9) == POL
    # P_to has fallen, but the base would steer 0.8 the other way: MOBC keeps the wheel ...
    assert [arb(POL, BASE, 0.1) == POL for _ in range(5)] == [True] * 5
    # ... and hands back on the first frame the base steers within 0.25 of it.
    near = Action(0.45, 0.8, 0.0)
    assert arb(POL, near, 0.1) == near and arb.authority == 0.0
    # A base that never agrees gets the wheel back after max_hold_s (1 s = 10 frames).
    assert arb(POL, BASE, 0.9) == POL
    held = [arb(POL, BASE, 0.1) == POL for _ in range(12)]
    assert held[:10] == [True] * 10 and not held[-1]
    # Without the option, P_to alone decides: the same frames hand back at once.
    plain = Arbiter(FusionConfig("gate", dwell_s=0.0, ramp_s=0.0), dt=0.1)
    plain(POL, BASE, 0.9)
    assert plain(POL, BASE, 0.1) == BASE


def _seen(*objects, speed: float = 10.0):
    """A perception of ``objects`` ((x, y, speed) in the world) around an ego at the origin
    heading +x (so +y is on its right) at ``speed``, and that ego's motion state."""
    from sim.sensors.perception import DetectedObject, Perception
    from sim.world.core import MotionState

    ego = MotionState(speed, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    det = tuple(DetectedObject(x, y, 0.0, v) for x, y, v in objects)
    return Perception(det, None, math.inf), ego


def test_beside_reads_the_cars_own_perception_in_the_ego_frame():
    assert beside(*_seen((2.0, 3.5, 10.0))) == (False, True)  # alongside, one lane right
    assert beside(*_seen((-1.0, -2.0, 10.0))) == (True, False)  # overlapping, on the left
    assert beside(*_seen((15.0, 3.5, 10.0))) == (False, False)  # well ahead
    assert beside(*_seen((0.0, 0.3, 10.0))) == (False, False)  # in line: a leader, not beside
    assert beside(*_seen((0.0, 8.0, 10.0))) == (False, False)  # two lanes over
    # Behind: beside only when it closes fast enough to be alongside within 2.5 s.
    assert beside(*_seen((-20.0, 3.5, 10.0))) == (False, False)
    assert beside(*_seen((-20.0, 3.5, 16.0))) == (False, True)
    # The ego frame turns with the ego: heading +y, a car at +x is on its left.
    p, m = _seen((3.5, 0.0, 10.0))
    from dataclasses import replace

    assert beside(p, replace(m, heading=math.pi / 2)) == (True, False)


def test_side_yield_gives_the_base_the_wheel_while_mobc_steers_toward_a_car_beside():
    cfg = FusionConfig("gate", dwell_s=0.0, ramp_s=0.2, steer_only=True, side_yield=0.1)
    arb = Arbiter(cfg, dt=0.1)
    keep = Action(0.05, 0.2, 0.0)  # MOBC keeps its course ...
    away = Action(-0.4, 0.5, 0.0)  # ... while the base steers left, away from a car on the right
    for _ in range(3):
        arb(keep, away, 0.9)
    assert arb.authority == 1.0
    out = arb(keep, away, 0.9, (False, True))
    assert out.steer == away.steer and arb.authority == 0.0 and arb.yielded
    # A car on the other side, or MOBC steering away from it too, does not yield.
    assert arb(keep, away, 0.9, (True, False)).steer > away.steer and not arb.yielded
    # Back in control, the steering weight ramps up again (0.2 s = 2 frames from 0).
    assert arb.authority == 0.5
    assert arb(keep, Action(0.0, 0.5, 0.0), 0.9, (False, True)).steer == keep.steer
    # Without the option the same frame stays MOBC's.
    plain = Arbiter(FusionConfig("gate", dwell_s=0.0, ramp_s=0.0, steer_only=True), dt=0.1)
    assert plain(keep, away, 0.9, (False, True)).steer == keep.steer


@pytest.mark.parametrize("mode", ["gate", "blend"])
def test_a_side_yield_takes_the_steering_only_mobc_keeps_its_pedals(mode):
    arb = Arbiter(FusionConfig(mode, dwell_s=0.0, ramp_s=0.0, side_yield=0.1), dt=0.1)
    out = arb(POL, BASE, 0.9, (False, True))  # MOBC steers 0.8 further right, a car on the right
    w = 1.0 if mode == "gate" else 0.9
    assert out.steer == BASE.steer and arb.yielded
    assert out.brake == pytest.approx(w * POL.brake) and out.throttle == pytest.approx(
        (1 - w) * BASE.throttle
    )
    # No car beside: exactly the arbitration without the option (eq. 4 in blend).
    free = arb(POL, BASE, 0.9)
    assert not arb.yielded
    assert free == (POL if mode == "gate" else blend(POL, BASE, 0.9))


@pytest.mark.parametrize(
    "kw",
    [
        {"mode": "vote"},
        {"side_yield": -0.1},
        {"side_yield": 2.5},
        {"side_yield": float("nan")},
        {"side_yield": True},
        {"mode": "gate", "agree_steer": 0.0},
        {"mode": "gate", "agree_steer": 2.5},
        {"mode": "blend", "agree_steer": 0.25},
        {"mode": "gate", "agree_steer": 0.25, "max_hold_s": -1.0},
        {"mode": "gate", "max_hold_s": float("inf")},
        {"tau_on": 0.2, "tau_off": 0.5},
        {"tau_on": float("nan")},
        {"dwell_s": -1.0},
        {"tau_on": True},
        {"mode": "gate", "tau_share": 0.0},
        {"mode": "gate", "tau_share": 1.0},
        {"mode": "gate", "tau_share": True},
        {"mode": "blend", "tau_share": 0.05},
    ],  # fmt: skip
)
def test_bad_settings_are_refused(kw):
    with pytest.raises(ValueError):
        FusionConfig(**kw)
    with pytest.raises(ValueError, match="unknown fusion settings"):
        FusionConfig.from_json({"mode": "gate", "typo": 1})


class _Const:
    """A policy with a fixed proposal and P_to, and a fusion of its own (as from a manifest)."""

    def __init__(self, p_to: float, fusion: FusionConfig | None) -> None:
        self.p_to, self.fusion = p_to, fusion

    def reset(self) -> None:
        pass

    def act(self, observation):
        return Action(0.0, 0.0, 1.0), self.p_to, None


def test_the_session_uses_the_models_fusion_and_reports_who_drove():
    gate = FusionConfig("gate", tau_on=0.5, tau_off=0.3, ramp_s=0.0)
    s = EpisodeSession("tiny-00", "expert", policy=_Const(0.4, gate), config=EMPTY, max_steps=20)
    recs = [s.step() for _ in range(20)]
    assert all(r.authority == 0.0 and r.a_exec == r.a_base for r in recs)  # gated off at 0.4
    assert s.result().mobc_share == 0.0 and s.result().fusion.startswith("gate")
    # The same P_to under eq. 4 gives MOBC 40 % of every frame; an explicit fusion wins.
    s2 = EpisodeSession("tiny-00", "expert", policy=_Const(0.4, gate), config=EMPTY,
                        max_steps=5, fusion=FusionConfig("blend"))  # fmt: skip
    r = s2.step()
    assert r.authority == pytest.approx(0.4) and r.a_exec.brake == pytest.approx(0.4)
    s3 = EpisodeSession("tiny-00", "expert", policy=_Const(0.9, gate), config=EMPTY, max_steps=10)
    recs = [s3.step() for _ in range(10)]
    assert all(r.a_exec.brake == 1.0 for r in recs) and s3.result().mobc_share == 1.0


class _Steer(_Const):
    """A policy that steers ``steer`` with P_to 0.9."""

    def __init__(self, steer: float) -> None:
        super().__init__(0.9, None)
        self.steer = steer

    def act(self, observation):
        return Action(self.steer, 0.0, 0.0), 0.9, None


@pytest.mark.parametrize("toward", [True, False])
def test_the_session_yields_the_steering_toward_a_car_its_perception_sees_beside(toward):
    from sim.sensors.perception import perceive
    from tests.sim.helpers import route_of

    cfg = FusionConfig("gate", dwell_s=0.0, ramp_s=0.0, steer_only=True, side_yield=0.1)
    pol = _Steer(0.0)
    probe = EpisodeSession(route_of("highway"), "expert", policy=pol, config=EMPTY, max_steps=4,
                           fusion=cfg)  # fmt: skip
    w = probe.world
    ego = w.ego.lane_index
    other = (*ego[:2], 1 if ego[2] == 0 else ego[2] - 1)
    lon = w.road.network.get_lane(other).local_coordinates(w.ego.position)[0]
    w.traffic.spawn_at(other, lon, speed=float(w.ego.speed))
    left, right = beside(perceive(w, w.perception_rng), w.motion)
    assert left != right, "the car spawned alongside must be on one side"
    assert right == (other[2] > ego[2])  # highway lanes are numbered toward +y, the right
    pol.steer = steer = (0.5 if right else -0.5) * (1 if toward else -1)
    recs = [probe.step() for _ in range(4)]
    if toward:  # the base keeps its own steering while the car is beside
        assert all(r.a_exec.steer == r.a_base.steer for r in recs)
        assert probe.result().side_yields == 4
    else:
        assert all(r.a_exec.steer == pytest.approx(steer) for r in recs)
        assert probe.result().side_yields == 0


def test_a_policy_put_in_later_brings_its_fusion():
    """The live loop builds its session without a policy and puts the served model in (and
    swaps it): the model's own fusion must follow it, or the live car would arbitrate a gated
    model through eq. 4."""
    gate = FusionConfig("gate", tau_on=0.5, tau_off=0.3, ramp_s=0.0)
    s = EpisodeSession("tiny-00", "expert", config=EMPTY, max_steps=20)
    s.set_policy(_Const(0.4, gate))
    r = s.step()
    assert s.arbiter.config == gate and r.authority == 0.0 and r.a_exec == r.a_base
    s.set_policy(_Const(0.4, None))  # a hot swap to a model without a setting: eq. 4
    r = s.step()
    assert r.authority == pytest.approx(0.4) and r.a_exec.brake == pytest.approx(0.4)
    s.set_policy(None)
    assert s.step().authority is None
    # A session given a fusion keeps it across swaps.
    s4 = EpisodeSession("tiny-00", "expert", config=EMPTY, max_steps=5,
                        fusion=FusionConfig("blend"))  # fmt: skip
    s4.set_policy(_Const(0.4, gate))
    assert s4.step().authority == pytest.approx(0.4)


def test_a_given_share_defers_to_the_thresholds_a_model_chose_under_it():
    """``resolve``: an explicit setting wins, except that one with a ``tau_share`` lets each
    model drive with the thresholds it chose under that share; pi_0 (none chosen) keeps the
    given ones. Run through a session, as validation and the live loop use it."""
    from sim.hil.fusion import resolve

    given = FusionConfig("gate", tau_on=0.5, tau_off=0.3, tau_share=0.05, ramp_s=0.0)
    chose = FusionConfig("gate", tau_on=0.8, tau_off=0.6, tau_share=0.05, ramp_s=0.0)
    other = FusionConfig("gate", tau_on=0.8, tau_off=0.6, tau_share=0.2, ramp_s=0.0)
    assert resolve(given, chose) is chose and resolve(None, chose) is chose
    assert resolve(given, None) is given and resolve(given, other) is given
    plain = FusionConfig("gate", tau_on=0.5, tau_off=0.3, ramp_s=0.0)
    assert resolve(plain, chose) is plain  # no share asked: the given thresholds, as before
    # P_to 0.7: above the given 0.5, below the chosen 0.8.
    s = EpisodeSession("tiny-00", "expert", policy=_Const(0.7, chose), config=EMPTY,
                       max_steps=5, fusion=given)  # fmt: skip
    assert s.step().authority == 0.0 and "share 0.05" in s.arbiter.config.describe()
    s = EpisodeSession("tiny-00", "expert", policy=_Const(0.7, None), config=EMPTY,
                       max_steps=5, fusion=given)  # fmt: skip
    assert s.step().authority == 1.0


def test_steer_only_brake_safe_hears_mobcs_brake_while_it_steers():
    brake = Action(0.6, 0.0, 0.7)  # MOBC steers and brakes hard; the base is on the throttle
    plain = Arbiter(FusionConfig("gate", steer_only=True, brake_safe=False, ramp_s=0.0))
    assert plain(brake, BASE, 0.9).brake == 0.0  # steer-only: the base's pedals alone
    cfg = FusionConfig("gate", steer_only=True, brake_safe=True, ramp_s=0.0, dwell_s=0.0)
    arb = Arbiter(cfg)
    a = arb(brake, BASE, 0.9)
    assert a.steer == pytest.approx(0.6) and a.brake == pytest.approx(0.7) and a.throttle == 0.0
    # MOBC steering but not braking: the base keeps its throttle (MOBC never adds throttle).
    coast = Action(0.6, 1.0, 0.0)
    assert arb(coast, BASE, 0.9).throttle == pytest.approx(BASE.throttle)
    # Once the gate has handed back, MOBC's brake no longer counts.
    assert arb(brake, BASE, 0.1) == BASE
    # On a side-yield frame MOBC holds no steering, so it has no say on the brake either.
    sy = Arbiter(FusionConfig("gate", steer_only=True, brake_safe=True, ramp_s=0.0,
                              side_yield=0.1))  # fmt: skip
    assert sy(brake, BASE, 0.9, beside=(False, True)) == BASE


def test_a_validation_kept_under_the_old_steer_only_brake_safe_rule_is_not_reused():
    """Before session 28 brake_safe did nothing under steer_only; a pi_opt validation kept
    under that pair then is another measurement, so its key differs (other fusions' keys do not
    change: their kept validations stay valid)."""
    from workflow.rounds import RoundsConfig, _val_key

    def key(**fusion):
        f = FusionConfig("gate", **fusion).to_json()
        return _val_key(RoundsConfig(url="sqlite://", agent="strong", supervisor="experienced",
                                     rounds=1, fusion=f))  # fmt: skip

    both = key(steer_only=True, brake_safe=True)
    assert '"arbitration":2' in both
    assert "arbitration" not in key(steer_only=True) and "arbitration" not in key(brake_safe=True)
