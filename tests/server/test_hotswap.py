"""Hot swaps in the live loop with two models whose outputs tell them apart: every frame's
MOBC proposal is the one of the version it names, and swaps change what is served; a corrupt
model activated over REST is refused, kept out, and the refusal is shown."""

from __future__ import annotations

import threading
import time

import pytest
import torch

from server.hotswap import load_verified
from server.live_recorder import FrameMsg
from tests.server.test_loop import loop_factory, probe, wait_for  # noqa: F401  (fixtures)
from trainer.agent import ModelRef, resolve_model
from trainer.checkpoint import load_checkpoint, save_checkpoint

STEER = {101: 0.6, 102: -0.6}
"""Each version's constant steering proposal (tanh of its head bias); P_to ~ 0, so the base
agent drives and the car stays on the road."""


def _constant_model(path, steer: float) -> None:
    net, _ = load_checkpoint(resolve_model("pi0").path)
    with torch.no_grad():
        net.head_act.weight.zero_()
        net.head_act.bias.copy_(torch.tensor([float(torch.atanh(torch.tensor(steer))), 0.0, -4.0]))
        net.head_to.weight.zero_()
        net.head_to.bias.fill_(-6.0)
    save_checkpoint(net, path)


@pytest.fixture(scope="module")
def two_models(tmp_path_factory, probe):  # noqa: F811
    d = tmp_path_factory.mktemp("swap")
    out = {}
    for v, steer in STEER.items():
        _constant_model(d / f"v{v}.safetensors", steer)
        out[v] = load_verified(ModelRef(str(d / f"v{v}.safetensors"), version=v), probe)
    return out


def _who(m: FrameMsg) -> int | None:
    """The version whose policy made this frame's proposal, read from the proposal itself."""
    a = m.record.a_mobc
    if a is None:
        return None
    return min(STEER, key=lambda v: abs(STEER[v] - a.steer))


def test_the_two_models_are_told_apart_by_their_output(two_models, probe):  # noqa: F811
    for v, m in two_models.items():
        m.policy.reset()
        a, p_to, _ = m.policy.act(probe)
        assert a.steer == pytest.approx(STEER[v], abs=1e-3) and p_to < 0.01


def test_every_frame_is_the_version_it_names_and_swaps_change_it(loop_factory, two_models):  # noqa: F811
    lp, rec = loop_factory(model=two_models[101])
    wait_for(lambda: len(rec.of(FrameMsg)) >= 5)
    n_swaps = 40

    def swapper() -> None:
        """Offer the other version once the loop took the previous offer, 40 times."""
        for i in range(n_swaps):
            before = lp.stats.swaps
            lp.mailbox.offer(two_models[102 if i % 2 == 0 else 101])
            wait_for(lambda b=before: lp.stats.swaps > b, 20, 0.005)
            f0 = len(rec.of(FrameMsg))
            wait_for(lambda f=f0: len(rec.of(FrameMsg)) >= f + 2, 20, 0.005)  # 2 frames each

    t = threading.Thread(target=swapper)
    t.start()
    t.join(300)
    assert not t.is_alive()
    time.sleep(0.2)
    frames = rec.of(FrameMsg)
    assert lp.stats.swaps == n_swaps
    assert all(m.model_version in STEER for m in frames)
    # Each frame's proposal is the named version's: the version recorded is the one that drove.
    wrong = [(m.record.frame, m.model_version, m.record.a_mobc) for m in frames
             if _who(m) != m.model_version]  # fmt: skip
    assert wrong == []
    served = [m.model_version for m in frames]
    changes = sum(1 for x, y in zip(served, served[1:], strict=False) if x != y)
    assert changes >= 0.9 * n_swaps, (changes, n_swaps)  # most swaps changed what is served
    assert served.count(101) > 2 * n_swaps * 0.4 and served.count(102) > 2 * n_swaps * 0.4
    # Base alone on request (None), then no proposal at all.
    lp.mailbox.offer(None)
    wait_for(lambda: lp.latest.get().model_version is None)
    assert lp.latest.get().p_to is None


def test_a_swapped_in_model_drives_under_its_own_fusion(  # noqa: F811
    loop_factory,  # noqa: F811
    two_models,
    tmp_path,
    probe,  # noqa: F811
):
    """A model whose manifest says "gate" is arbitrated by the gate once swapped in (the live
    loop puts policies into sessions built without one): at its P_to of ~0 the base drives
    alone (authority 0), where eq. 4 still gives it a sliver (authority = P_to > 0)."""
    _constant_model(tmp_path / "g.safetensors", STEER[101])
    net, _ = load_checkpoint(tmp_path / "g.safetensors")
    save_checkpoint(net, tmp_path / "g.safetensors", settings={"fusion": {"mode": "gate"}})
    gated = load_verified(ModelRef(str(tmp_path / "g.safetensors"), version=103), probe)
    assert gated.policy.fusion is not None and gated.policy.fusion.mode == "gate"
    lp, rec = loop_factory(model=two_models[101])
    wait_for(lambda: len(rec.of(FrameMsg)) >= 3)
    lp.mailbox.offer(gated)
    wait_for(lambda: sum(m.model_version == 103 for m in rec.of(FrameMsg)) >= 5, 30)
    frames = rec.of(FrameMsg)
    blend = [m.record.authority for m in frames if m.model_version == 101]
    gate = [m.record for m in frames if m.model_version == 103]
    assert blend and all(a is not None and 0.0 < a < 0.01 for a in blend), blend
    assert all(r.authority == 0.0 and r.a_exec == r.a_base for r in gate), gate[:3]


@pytest.mark.timing
def test_swaps_under_load_add_no_overruns(loop_factory, two_models):  # noqa: F811
    lp, _ = loop_factory(model=two_models[101])
    o0 = lp.stats.overruns
    time.sleep(4.0)  # the baseline: the same loop, no swaps
    base_overruns = lp.stats.overruns - o0
    o1 = lp.stats.overruns
    for i in range(50):
        lp.mailbox.offer(two_models[102 if i % 2 == 0 else 101])
        time.sleep(0.08)
    # A swap is a pointer handed over at the top of a tick (the loading and the test inference
    # happened before, elsewhere): 50 of them add no overruns beyond noise.
    assert lp.stats.overruns - o1 <= base_overruns + 2
    assert lp.stats.swaps >= 40


@pytest.mark.server
def test_a_corrupt_model_activated_over_rest_is_refused_and_shown(tmp_path):
    from fastapi.testclient import TestClient

    from server.app import create_app
    from storage import registry
    from storage.engine import write_transaction
    from tests.server.test_app import settings

    bad = tmp_path / "corrupt.safetensors"
    bad.write_bytes(b"\x00" * 4096)  # registered as it is: the sha matches, the file is junk
    import hashlib

    sha = hashlib.sha256(bad.read_bytes()).hexdigest()
    with TestClient(create_app(settings(tmp_path))) as c:
        from tests.server.test_app import wait_for as app_wait

        app_wait(lambda: c.get("/api/session").json()["state"] == "running")
        lv = c.app.state.live
        rec1 = registry.get(lv.engine, 1)
        vid = write_transaction(lv.engine, lambda s: registry.register_in(
            s, str(bad), sha, rec1.config, role="candidate", parent_id=1))  # fmt: skip
        tick0 = c.get("/api/session").json()["tick"]
        assert c.post(f"/api/models/{vid}/activate").status_code == 200
        app_wait(lambda: str(vid) in c.get("/health").json()["model_watcher"]["refused"], 10)
        health = c.get("/health").json()
        assert "cannot load" in health["model_watcher"]["refused"][str(vid)]
        app_wait(lambda: c.get("/api/session").json()["tick"] > tick0 + 15)  # a second on
        s = c.get("/api/session").json()
        assert s["model_version"] == 1 and s["model"] == "v1"  # pi_0 kept serving
        assert lv.loop.stats.swaps == 0
