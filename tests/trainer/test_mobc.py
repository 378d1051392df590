"""MOBC: shapes through every head, the loss formula, overfitting, checkpoints, flip symmetry."""

import json

import numpy as np
import pytest
import torch

from trainer.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from trainer.dataset import LATERAL_MOTION
from trainer.losses import ALPHA, GAMMA, mobc_loss
from trainer.model import Mobc, MobcConfig, parameter_count
from trainer.policy import MobcPolicy

SMALL = dict(image_hw=(24, 32), window=2, dropout=0.0)


def _batch(n: int, seed: int = 0, window: int = 2, hw=(24, 32)) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    steer = torch.rand(n, generator=g) * 2 - 1
    imgs = torch.rand(n, window, 3, 3, *hw, generator=g)
    # Make the label depend on the image, so the network can fit it: brighten the right half.
    imgs[..., hw[1] // 2 :] += 0.3 * steer[:, None, None, None, None, None]
    imgs = imgs.clamp(0, 1)
    return {
        "images": imgs,
        "motion": torch.randn(n, window, 12, generator=g),
        "action": torch.stack(
            [steer, torch.rand(n, generator=g), (torch.rand(n, generator=g) > 0.7).float()], 1
        ),
        "brake": (torch.rand(n, generator=g) > 0.7).float(),
        "intervention": (torch.rand(n, generator=g) > 0.8).float(),
        "targets": torch.randn(n, 8, generator=g) * 10,
    }


@pytest.mark.parametrize(
    "cfg",
    [
        MobcConfig(**SMALL),
        MobcConfig(backbone="resnet18", **SMALL),
        MobcConfig(no_state_encoder=True, **SMALL),
        MobcConfig(no_transformer=True, **SMALL),
    ],
    ids=["tiny", "resnet18", "no_state_encoder", "no_transformer"],
)
def test_shapes_and_dtypes_through_every_head(cfg):
    m = Mobc(cfg).eval()
    b = _batch(3)
    out = m.predict(b["images"], b["motion"], b["targets"])
    for k in ("steer", "throttle", "brake_logit", "to_logit"):
        assert out[k].shape == (3,) and out[k].dtype == torch.float32
    assert (out["steer"].abs() <= 1).all() and (
        (out["throttle"] >= 0) & (out["throttle"] <= 1)
    ).all()
    loss, info = m(b)
    assert loss.ndim == 0 and set(info) == {"loss", "l_act", "l_brk", "l_to"}
    assert parameter_count(m) > 0


def test_default_has_4_transformer_layers():
    m = Mobc(MobcConfig())
    assert len(m.encoder.layers) == 4
    with pytest.raises(ValueError):
        MobcConfig(backbone="vgg")


def test_loss_matches_the_formula():
    torch.manual_seed(0)
    out = {"steer": torch.tensor([0.2, -0.5]), "throttle": torch.tensor([0.6, 0.1]),
           "brake": torch.tensor([0.05, 0.4]), "brake_logit": torch.tensor([1.5, -0.3]), "to_logit": torch.tensor([-2.0, 0.7])}  # fmt: skip
    batch = {"action": torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 1.0]]),
             "brake": torch.tensor([0.0, 1.0]), "intervention": torch.tensor([1.0, 0.0])}  # fmt: skip

    def focal(z, y):
        p = 1 / (1 + np.exp(-z))
        pt = p if y == 1 else 1 - p
        at = ALPHA if y == 1 else 1 - ALPHA
        return -at * (1 - pt) ** GAMMA * np.log(pt)

    mse = np.mean([(0.2 - 0.0) ** 2, (0.6 - 1.0) ** 2, (0.05 - 0.0) ** 2,
                   (-0.5 + 1.0) ** 2, (0.1 - 0.0) ** 2, (0.4 - 1.0) ** 2])  # fmt: skip
    brk = np.mean([focal(1.5, 0), focal(-0.3, 1)])
    to = np.mean([focal(-2.0, 1), focal(0.7, 0)])
    total, parts = mobc_loss(out, batch)
    assert float(parts["l_act"]) == pytest.approx(mse, rel=1e-6)
    assert float(parts["l_brk"]) == pytest.approx(brk, rel=1e-5)
    assert float(parts["l_to"]) == pytest.approx(to, rel=1e-5)
    assert float(total) == pytest.approx(1.0 * mse + 0.8 * brk + 1.2 * to, rel=1e-5)


@pytest.mark.slow
def test_overfits_64_samples():
    torch.manual_seed(0)
    m = Mobc(MobcConfig(**SMALL)).train()
    b = _batch(64)
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    first = None
    for _ in range(200):
        loss, _ = m(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first if first is not None else float(loss.detach())
    m.eval()
    with torch.no_grad():
        final = float(m(b)[0])
    assert final < 0.1 * first, (first, final)


def test_checkpoint_round_trip_is_bit_exact(tmp_path):
    torch.manual_seed(1)
    m = Mobc(MobcConfig(**SMALL)).eval()
    b = _batch(4)
    man = save_checkpoint(
        m, tmp_path / "m1", parent=None, dataset={"frames": 10}, metrics={"da": 0.5}
    )
    m2, man2 = load_checkpoint(tmp_path / "m1")
    assert man2["sha256"] == man["sha256"] and man2["metrics"] == {"da": 0.5}
    with torch.no_grad():
        o1, o2 = (
            m.predict(b["images"], b["motion"], b["targets"]),
            m2.predict(b["images"], b["motion"], b["targets"]),
        )
    for k in o1:
        assert torch.equal(o1[k], o2[k])
    assert not list(tmp_path.glob(".m1*"))  # no temp files left behind


def test_corrupted_truncated_and_nan_checkpoints_are_refused(tmp_path):
    m = Mobc(MobcConfig(**SMALL))
    save_checkpoint(m, tmp_path / "ok")
    data = (tmp_path / "ok.safetensors").read_bytes()
    # Corrupted: one byte flipped.
    (tmp_path / "bad.safetensors").write_bytes(data[:100] + bytes([data[100] ^ 0xFF]) + data[101:])
    (tmp_path / "bad.json").write_text((tmp_path / "ok.json").read_text())
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        load_checkpoint(tmp_path / "bad")
    # Truncated.
    (tmp_path / "bad.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        load_checkpoint(tmp_path / "bad")
    # Truncated with a matching sha (someone rewrote the manifest): still refused, by the parser.
    import hashlib

    man = json.loads((tmp_path / "ok.json").read_text())
    man["sha256"] = hashlib.sha256(data[: len(data) // 2]).hexdigest()
    (tmp_path / "bad.json").write_text(json.dumps(man))
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "bad")
    # NaN weights: never saved, and refused on load when written some other way.
    from safetensors.torch import save as st_save

    with torch.no_grad():
        next(m.parameters()).fill_(float("nan"))
    with pytest.raises(CheckpointError, match="non-finite"):
        save_checkpoint(m, tmp_path / "nan")
    assert not (tmp_path / "nan.safetensors").exists()
    blob = st_save({k: v.contiguous() for k, v in m.state_dict().items()})
    (tmp_path / "nan.safetensors").write_bytes(blob)
    man = json.loads((tmp_path / "ok.json").read_text())
    man["sha256"] = hashlib.sha256(blob).hexdigest()
    (tmp_path / "nan.json").write_text(json.dumps(man))
    with pytest.raises(CheckpointError, match="non-finite"):
        load_checkpoint(tmp_path / "nan")
    # Shapes that do not fit the config.
    man = json.loads((tmp_path / "ok.json").read_text())
    man["config"]["d_model"] = 64
    (tmp_path / "ok.json").write_text(json.dumps(man))
    with pytest.raises(CheckpointError, match="shape|fit"):
        load_checkpoint(tmp_path / "ok")
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(tmp_path / "nothing")


def _mirror(b):
    out = dict(b)
    out["images"] = b["images"][:, :, [2, 1, 0]].flip(-1)
    mo = b["motion"].clone()
    mo[..., list(LATERAL_MOTION)] *= -1
    out["motion"] = mo
    a = b["action"].clone()
    a[:, 0] *= -1
    out["action"] = a
    t = b["targets"].clone()
    t[:, 1::2] *= -1
    out["targets"] = t
    return out


@pytest.mark.slow
def test_flip_symmetry_after_training_on_both():
    # One thread, whatever earlier tests left: the figures then do not move with the reduction
    # order (session 29: corr 0.846 on one thread, 0.970 on two; trained without the mirrored
    # half it is 0.51 / 0.57 and the ratio below 0.60 / 0.58, so the bounds sit between).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _flip_symmetry()
    finally:
        torch.set_num_threads(threads)


def _flip_symmetry() -> None:
    torch.manual_seed(2)
    m = Mobc(MobcConfig(**SMALL)).train()
    untrained = Mobc(MobcConfig(**SMALL)).eval()
    b = _batch(32, seed=3)
    mb = _mirror(b)
    both = {k: torch.cat([b[k], mb[k]]) for k in b}
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    for _ in range(200):
        loss, _ = m(both)
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.eval()
    # Scored on held-out samples: the symmetry must generalise, not be memorised.
    h = _batch(64, seed=99)
    mh = _mirror(h)
    with torch.no_grad():
        s = m.predict(h["images"], h["motion"], h["targets"])["steer"]
        sm = m.predict(mh["images"], mh["motion"], mh["targets"])["steer"]
        s0 = untrained.predict(h["images"], h["motion"], h["targets"])["steer"]
        sm0 = untrained.predict(mh["images"], mh["motion"], mh["targets"])["steer"]
    # Mirrored inputs give mirrored steering on samples it never saw, far more than an
    # untrained network does (whose outputs also move with the mirrored brightness).
    assert torch.corrcoef(torch.stack([s, -sm]))[0, 1] > 0.75
    assert float((s + sm).abs().mean()) < 0.45 * float((s0 + sm0).abs().mean())


def test_policy_keeps_history_and_resets():
    m = Mobc(MobcConfig(**SMALL))
    p = MobcPolicy(m)
    views = tuple(
        np.random.default_rng(0).integers(0, 255, (144, 256, 3), dtype=np.uint8) for _ in range(3)
    )
    a, p_to, unc = p.act_arrays(views, np.zeros(12), np.zeros(8))
    # The served P_to and steering are the model's on the padded window (the first frame
    # repeated), not just numbers in range.
    from trainer.processor import ViewProcessor

    img = torch.from_numpy(np.ascontiguousarray(ViewProcessor(m.cfg.image_hw).from_render(views)
                                                .transpose(0, 3, 1, 2)))  # fmt: skip
    with torch.no_grad():
        ref = m.predict(img[None, None].expand(1, m.cfg.window, *img.shape),
                        torch.zeros(1, m.cfg.window, 12), torch.zeros(1, 8))  # fmt: skip
    assert p_to == pytest.approx(float(torch.sigmoid(ref["to_logit"][0])), abs=1e-5)
    assert a.steer == pytest.approx(float(ref["steer"][0]), abs=1e-5) and unc is None
    # A calibration (a, b) is applied to the logit: sigmoid(a * logit + b).
    _, p_cal, _ = MobcPolicy(m, calibration=(2.0, -1.0)).act_arrays(views, np.zeros(12),
                                                                   np.zeros(8))  # fmt: skip
    assert p_cal == pytest.approx(float(torch.sigmoid(2.0 * ref["to_logit"][0] - 1.0)), abs=1e-5)
    assert len(p._views) == m.cfg.window
    p.act_arrays(views, np.ones(12), np.zeros(8))
    assert np.array_equal(p._motion[-1], np.ones(12))
    p.reset()
    assert len(p._views) == 0


def test_policy_with_cached_features_equals_predict_on_the_window():
    """act() runs the backbone only on the newest views and reuses past features; its output
    must equal predict() on the same window, preprocessed the way the dataset does it."""
    from storage.images import encode_jpeg
    from trainer.processor import ViewProcessor

    torch.manual_seed(0)
    m = Mobc(MobcConfig(image_hw=(72, 128), window=3, dropout=0.0)).eval()
    p = MobcPolicy(m)
    rng = np.random.default_rng(1)
    frames = [
        (tuple(rng.integers(0, 255, (144, 256, 3), dtype=np.uint8) for _ in range(3)), rng.normal(size=12))
        for _ in range(5)
    ]  # fmt: skip

    def prep(views):  # BGR full size -> stored JPEG -> the dataset's (3, 3, 72, 128) uint8 RGB
        small = ViewProcessor((72, 128)).from_stored([encode_jpeg(v) for v in views])
        return torch.from_numpy(small.transpose(0, 3, 1, 2).copy())

    for k, (views, motion) in enumerate(frames):
        tg = np.arange(8, dtype=np.float32) + k
        a, p_to, _ = p.act_arrays(views, motion, tg)
        window = [frames[max(j, 0)] for j in range(k - 2, k + 1)]
        imgs = torch.stack([prep(v) for v, _ in window])[None]
        mot = torch.tensor(np.stack([mo for _, mo in window]), dtype=torch.float32)[None]
        with torch.no_grad():
            out = m.predict(imgs, mot, torch.from_numpy(tg)[None])
        assert a.steer == pytest.approx(float(out["steer"][0]), abs=1e-5)
        assert p_to == pytest.approx(float(torch.sigmoid(out["to_logit"][0])), abs=1e-5)


def test_policy_applies_the_regressed_brake_when_the_brake_head_fires():
    m = Mobc(MobcConfig(**SMALL))
    views = tuple(np.zeros((24, 32, 3), np.uint8) for _ in range(3))
    with torch.no_grad():
        for head in (m.head_brake, m.head_act):
            head.weight.zero_()
        m.head_brake.bias.fill_(5.0)  # brake decision: yes
        m.head_act.bias.copy_(torch.tensor([0.0, 2.0, float(np.log(0.3 / 0.7))]))  # brake 0.3
    a, _, _ = MobcPolicy(m).act_arrays(views, np.zeros(12), np.zeros(8))
    assert a.brake == pytest.approx(0.3, abs=1e-5) and a.throttle == 0.0  # gentle, not 1.0
    with torch.no_grad():
        m.head_brake.bias.fill_(-5.0)
    a, _, _ = MobcPolicy(m).act_arrays(views, np.zeros(12), np.zeros(8))
    assert a.brake == 0.0 and a.throttle == pytest.approx(1 / (1 + np.exp(-2.0)), abs=1e-5)


def test_action_loss_ignores_masked_samples_but_takeover_loss_does_not():
    """D_Dep samples (act_mask 0) train P_to only: their action labels change nothing in
    L_act / L_brk, while L_to sees them."""
    b = _batch(8, seed=3)
    out = {
        "steer": torch.zeros(8), "throttle": torch.zeros(8), "brake": torch.zeros(8),
        "brake_logit": torch.zeros(8), "to_logit": torch.zeros(8),
    }  # fmt: skip
    mask = torch.tensor([1.0, 1, 1, 1, 0, 0, 0, 0])
    b1 = dict(b, act_mask=mask)
    b2 = dict(b1, action=b["action"].clone(), brake=b["brake"].clone())
    b2["action"][4:] = torch.tensor([1.0, 1.0, 1.0])  # wild labels on the masked half
    b2["brake"][4:] = 1.0
    _, p1 = mobc_loss(out, b1)
    _, p2 = mobc_loss(out, b2)
    assert p1["l_act"] == p2["l_act"] and p1["l_brk"] == p2["l_brk"]
    ref = ((torch.zeros(4, 3) - b["action"][:4]) ** 2).mean()
    assert float(p1["l_act"]) == pytest.approx(float(ref), rel=1e-5)
    b3 = dict(b1, intervention=1 - b["intervention"])
    _, p3 = mobc_loss(out, b3)
    assert p3["l_act"] == p1["l_act"]
    # All-masked batch: zero action loss, no NaN.
    _, p4 = mobc_loss(out, dict(b, act_mask=torch.zeros(8)))
    assert float(p4["l_act"]) == 0.0 and float(p4["l_brk"]) == 0.0


def test_route_targets_reach_the_heads_and_can_be_switched_off():
    b = _batch(4, seed=5)
    m = Mobc(MobcConfig(**SMALL)).eval()
    with torch.no_grad():
        o1 = m.predict(b["images"], b["motion"], b["targets"])["steer"]
        o2 = m.predict(b["images"], b["motion"], -b["targets"])["steer"]
    assert not torch.allclose(o1, o2)
    with pytest.raises(ValueError, match="route target points"):
        m.predict(b["images"], b["motion"])
    off = Mobc(MobcConfig(route_targets=False, **SMALL)).eval()
    with torch.no_grad():
        assert torch.equal(
            off.predict(b["images"], b["motion"], b["targets"])["steer"],
            off.predict(b["images"], b["motion"], -b["targets"])["steer"],
        )


def test_grid_pooling_keeps_where_things_are():
    """The default per-view token sees a pattern's position; 'mean' pooling cannot, on a
    pattern whose features are translation-equivariant (a bright square moved sideways)."""
    torch.manual_seed(0)
    imgs = torch.zeros(2, 3, 72, 128)
    imgs[0, :, 30:40, 8:24] = 1.0  # left
    imgs[1, :, 30:40, 104:120] = 1.0  # right
    grid = Mobc(MobcConfig(image_hw=(72, 128))).eval()
    mean = Mobc(MobcConfig(image_hw=(72, 128), view_pool="mean")).eval()
    with torch.no_grad():
        g = grid.encode_views(imgs)
        mv = mean.encode_views(imgs)
    rel = lambda f: float((f[0] - f[1]).norm() / f.norm(dim=1).mean())  # noqa: E731
    assert rel(g) > 1.5 * rel(mv)  # 2.2x here; 1x if the grid were averaged away
