"""The live loop thread: real world, real clock; the recorder is a list (the database side is
tested through the app)."""

import threading
import time

import pytest
import torch

from server.hotswap import LoadedModel, SwapRefused, load_verified
from server.live_recorder import Abort, Begin, EventMsg, Finish, FrameMsg
from server.loop import LoopConfig, SupervisionLoop
from sim.world.core import World, observe
from trainer.agent import ModelRef, resolve_model
from trainer.checkpoint import load_checkpoint, save_checkpoint
from workflow.control import BRAKE, HumanInput


class ListRecorder:
    def __init__(self) -> None:
        self.msgs: list = []
        self.lock = threading.Lock()

    def put(self, m) -> None:
        with self.lock:
            self.msgs.append(m)

    def of(self, cls) -> list:
        with self.lock:
            return [m for m in self.msgs if isinstance(m, cls)]


def wait_for(cond, timeout: float = 20.0, step: float = 0.02) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("condition not met in time")
        time.sleep(step)


@pytest.fixture
def loop_factory():
    loops = []

    def make(**kw) -> tuple[SupervisionLoop, ListRecorder]:
        rec = ListRecorder()
        cfg = LoopConfig(**{"routes": ("tiny-00",), "agent": "weak", **kw.pop("cfg", {})})
        lp = SupervisionLoop(cfg, rec, **kw)
        loops.append(lp)
        lp.start()
        wait_for(lambda: lp.latest.get().state == "running")
        return lp, rec

    yield make
    for lp in loops:
        lp.stop()


def test_config_refusals():
    for kw, msg in [
        ({"routes": ()}, "at least one route"),
        ({"routes": ("nope-00",)}, "nope-00"),
        ({"agent": "expert"}, "base agent"),
        ({"rate_hz": 0.5}, "rate"),
        ({"deadman_s": 0.0}, "deadman"),
    ]:
        with pytest.raises(ValueError, match=msg):
            LoopConfig(**{"routes": ("tiny-00",), **kw})


@pytest.mark.timing
def test_deadman_brakes_within_500ms_and_holds_until_rearm(loop_factory):
    lp, rec = loop_factory()
    ticks: list[tuple[float, str, tuple]] = []
    lp.on_tick = lambda s, dt: ticks.append((time.monotonic(), s.mode, s.a_exec, s.speed))
    time.sleep(1.0)  # let it get going
    lp.controls.request("takeover")
    t_stop = None
    for _ in range(8):  # 8 inputs at 20 Hz, then silence
        lp.controls.set_input(HumanInput(steer=0.0, throttle=0.6))
        t_stop = time.monotonic()
        time.sleep(0.05)
    time.sleep(1.5)
    # New input does not resume control: only a re-arm does.
    lp.controls.set_input(HumanInput(throttle=1.0))
    time.sleep(0.3)
    assert lp.latest.get().mode == "deadman"
    braked = [t for t, mode, a, _ in ticks if mode == "deadman" and t > t_stop]
    assert braked, "the deadman never tripped"
    first_brake_frame = min(braked)
    assert first_brake_frame - t_stop <= 0.5 + 0.02  # the braking frame ran within the window
    assert all(a == (0.0, 0.0, 1.0) for t, mode, a, _ in ticks if mode == "deadman")
    speeds = [v for t, mode, _, v in ticks if mode == "deadman"]
    assert speeds[-1] < speeds[0]  # it is braking to a stop
    events = [m.transition.event for m in rec.of(EventMsg)]
    assert events[:2] == ["takeover", "deadman"] and "release" not in events
    assert lp.stats.deadman_stops == 1
    # Re-arming never applies the input state from before the stop (here: full throttle sent
    # during the stop): control resumes neutral until the supervisor sends a new state.
    lp.controls.request("rearm")
    wait_for(lambda: lp.latest.get().mode == "manual")
    assert lp.latest.get().a_human == (0.0, 0.0, 0.0)
    lp.controls.set_input(HumanInput(throttle=0.2))
    wait_for(lambda: lp.latest.get().a_human == (0.0, 0.2, 0.0))
    lp.controls.request("release")
    wait_for(lambda: lp.latest.get().mode == "autonomous")
    events = [m.transition.event for m in rec.of(EventMsg)]
    assert events[-2:] == ["rearm", "release"]
    # Frames driven in DEADMAN are recorded as the supervisor's (the car was not the policy's).
    dm = [m.record for m in rec.of(FrameMsg) if m.record.a_exec == BRAKE]
    assert dm and all(r.intervention == "manual" for r in dm)


class TickClock:
    """The deadman's clock, advanced by one period per loop tick (on the loop thread), so the
    deadman is counted in ticks whatever the machine's load; ``script`` runs there too, with
    the tick number, before the clock moves on."""

    def __init__(self, period: float, script) -> None:
        self.t, self.period, self.script, self.tick = 1000.0, period, script, 0
        self.modes: list[str] = []

    def __call__(self) -> float:
        return self.t

    def on_tick(self, snap, dt) -> None:
        self.modes.append(snap.mode)
        self.script(self.tick)
        self.tick += 1
        self.t += self.period


def _ticking(
    loop_factory, script, ticks: int, tick_s: float = 1.0 / 15.0
) -> tuple[SupervisionLoop, TickClock]:
    """``tick_s``: how far the clock moves per tick (more than the 15 Hz period: late ticks)."""
    from workflow.control import ControlEvents

    clock = TickClock(tick_s, lambda k: None)
    lp, _ = loop_factory(controls=ControlEvents(clock=clock), cfg={"rate_hz": 15.0})
    start = clock.tick
    clock.script = lambda k: script(lp, k - start)
    lp.on_tick = clock.on_tick
    wait_for(lambda: clock.tick >= start + ticks, timeout=120)
    return lp, clock


def test_the_deadman_trips_on_the_tick_its_window_ends(loop_factory):
    """0.5 s at 15 Hz: the last input's tick is followed by 6 manual ticks (0.40 s of silence
    + the next period is still within 0.5 s); the 7th would run past it, so it brakes."""
    last = 10

    def script(lp, k):
        if k == 0:
            lp.controls.request("takeover")
        elif 0 < k <= last:
            lp.controls.set_input(HumanInput(throttle=0.5))

    lp, clock = _ticking(loop_factory, script, 40)
    # The takeover lands on script tick 1, the first manual one; inputs follow on ticks 1..10.
    modes = clock.modes[clock.modes.index("manual") :]  # modes[i]: the mode of script tick i+1
    first_dm = modes.index("deadman")
    assert set(modes[:first_dm]) == {"manual"}
    assert first_dm - last == 6, modes[: first_dm + 2]  # ticks 11..16 manual, 17 brakes
    assert set(modes[first_dm:]) == {"deadman"} and lp.stats.deadman_stops == 1


@pytest.mark.parametrize(("tick_s", "silent_ticks"), [(0.3, 2), (0.2, 3)])
def test_late_ticks_brake_on_the_first_tick_past_the_window(loop_factory, tick_s, silent_ticks):
    """Issue "guard" 5: a loaded loop whose ticks come ``tick_s`` apart (not 1/15 s) measures
    silence on the clock from the last input, not in ticks: it brakes on the first tick whose
    silence plus one period passes 0.5 s (0.3 s ticks: the 2nd tick after the last input, at
    0.6 s; 0.2 s ticks: the 3rd), however few ticks that is. Counting ticks would wait for the
    7th (2.1 s at 0.3 s a tick)."""
    last = 5

    def script(lp, k):
        if k == 0:
            lp.controls.request("takeover")
        elif 0 < k <= last:
            lp.controls.set_input(HumanInput(throttle=0.5))

    lp, clock = _ticking(loop_factory, script, 20, tick_s=tick_s)
    modes = clock.modes[clock.modes.index("manual") :]
    first_dm = modes.index("deadman")
    # modes[i] is script tick i + 1's: the brake is on tick last + silent_ticks.
    assert first_dm + 1 - last == silent_ticks, modes[: first_dm + 2]
    assert lp.stats.deadman_stops == 1


def test_no_deadman_with_10hz_heartbeats_over_5s(loop_factory):
    def script(lp, k):
        if k == 0:
            lp.controls.request("takeover")
        elif k % 3 != 2:  # 10 Hz on a 15 Hz clock: two of every three ticks
            lp.controls.heartbeat()

    lp, clock = _ticking(loop_factory, script, 5 * 15 + 2)
    assert "manual" in clock.modes and "deadman" not in clock.modes
    assert lp.stats.deadman_stops == 0 and lp.latest.get().mode == "manual"


def test_manual_input_is_applied_with_its_sequence_number(loop_factory):
    lp, rec = loop_factory()
    lp.controls.request("takeover")
    lp.controls.set_input(HumanInput(steer=0.25, throttle=0.0, brake=0.4), seq=41)
    wait_for(lambda: lp.latest.get().input_seq == 41)
    s = lp.latest.get()
    assert s.mode == "manual" and s.a_exec == (0.25, 0.0, 0.4) and s.a_human == (0.25, 0.0, 0.4)
    fr = [m.record for m in rec.of(FrameMsg) if m.record.intervention == "manual"]
    assert fr and fr[-1].a_human.brake == 0.4


def test_prompt_pause_reset_and_next_route(loop_factory):
    lp, rec = loop_factory(cfg={"routes": ("tiny-00", "tiny-01"), "max_steps": 40})
    lp.controls.request("prompt", "slow down")
    wait_for(lambda: lp.latest.get().mode == "prompt")
    wait_for(lambda: any(m.record.intervention == "prompt" for m in rec.of(FrameMsg)))
    p = [m.record for m in rec.of(FrameMsg) if m.record.intervention == "prompt"]
    assert p[0].prompt == "slow down"
    lp.controls.request("prompt", "gibberish words")  # unparsable: dropped and counted
    wait_for(lambda: lp.stats.illegal_requests >= 1)
    lp.commands.request("pause")
    wait_for(lambda: lp.latest.get().state == "paused")
    f0 = lp.latest.get().frame
    time.sleep(0.4)
    assert lp.latest.get().frame == f0
    lp.commands.request("resume")
    # max_steps 40: the episode finishes and the playlist moves on to tiny-01.
    wait_for(lambda: lp.latest.get().route == "tiny-01" and lp.latest.get().state == "running")
    fin = rec.of(Finish)
    assert len(fin) == 1 and fin[0].result.steps == 40 and fin[0].result.route == "tiny-00"
    lp.commands.request("reset")
    wait_for(lambda: len(rec.of(Begin)) == 3)
    assert [a.reason for a in rec.of(Abort)] == ["reset"]
    assert lp.latest.get().mode == "autonomous"


@pytest.fixture(scope="module")
def probe():
    return observe(World("tiny-00", seed=0), cameras=True)


@pytest.fixture(scope="module")
def pi0_models(probe):
    ref = resolve_model("pi0")
    a = load_verified(ModelRef(ref.path, version=101), probe)
    b = load_verified(ModelRef(ref.path, version=102), probe)
    return a, b


def test_bad_models_are_refused(tmp_path, probe):
    ref = resolve_model("pi0")
    net, _ = load_checkpoint(ref.path)
    with torch.no_grad():
        for p in net.parameters():
            p.fill_(1e30)  # finite weights, non-finite outputs
    save_checkpoint(net, tmp_path / "overflow.safetensors")
    with pytest.raises(SwapRefused, match="test inference"):
        load_verified(ModelRef(str(tmp_path / "overflow.safetensors")), probe)
    (tmp_path / "junk.safetensors").write_bytes(b"not a model")
    with pytest.raises(SwapRefused, match="cannot load"):
        load_verified(ModelRef(str(tmp_path / "junk.safetensors")), probe)
    with pytest.raises(SwapRefused, match="cannot load"):
        load_verified(ModelRef(ref.path, sha256="0" * 64), probe)  # not the registered file


def test_loaded_model_reports_its_version(pi0_models):
    a, _ = pi0_models
    assert isinstance(a, LoadedModel) and a.version == 101 and a.label == "v101"


def test_overload_is_the_share_of_late_ticks_over_the_last_minute():
    """Issue "cockpit" 8: more than 5 % of the last minute's ticks late = overloaded; older
    ticks do not count."""
    from server.loop import LoopStats

    st = LoopStats()
    assert st.overrun_share() == 0.0 and not st.overloaded
    for i in range(900):  # a minute at 15 Hz, 4 % late
        st.recent.append((i / 15, i % 25 == 0))
    assert st.overrun_share() == pytest.approx(0.04, abs=0.002) and not st.overloaded
    for i in range(900, 1800):  # the next minute, 10 % late: the first no longer counts
        st.recent.append((i / 15, i % 10 == 0))
    assert st.overrun_share() == pytest.approx(0.10, abs=0.01) and st.overloaded
