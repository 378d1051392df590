"""Training-round pieces with exact expectations: DA on hand-made predictions, the learning-
rate schedule, and that a round is pure and seeded."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from tests.trainer.test_mobc import SMALL, _batch
from trainer.model import MobcConfig
from trainer.train import TrainConfig, evaluate_da, lr_at, train_round


class _Scripted(nn.Module):
    """Stands in for MOBC's heads: the prediction for sample k is row k of ``out``
    (k is carried in motion[:, -1, 0]); DA's bookkeeping is what is under test."""

    def __init__(self, out: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.out = out

    def predict(self, images, motion, targets=None):
        k = motion[:, -1, 0].long()
        return {name: v[k] for name, v in self.out.items()}


def _rows(labels):
    """Samples from (episode, intervention, steer, throttle, y_brk) tuples."""
    out = []
    for k, (ep, iv, st, th, brk) in enumerate(labels):
        out.append(
            {
                "images": torch.zeros(1, 3, 3, 4, 4),
                "motion": torch.full((1, 12), float(k)),
                "action": torch.tensor([st, th, brk]),
                "brake": torch.tensor(float(brk)),
                "intervention": torch.tensor(float(iv)),
                "episode": torch.tensor(ep),
            }
        )
    return out


def test_da_counts_exactly_the_right_frames():
    # Episode 1: 4 intervention frames, of which 2 are right; episode 2: 1 of 1 right;
    # episode 3 has no intervention frame (left out of DA). Non-intervention frames never count.
    labels = [
        (1, 1, 0.0, 0.5, 0),  # right: P_to high, steer/throttle close, brake decision right
        (1, 1, 0.2, 0.5, 0),  # wrong: steer off by 0.15 > 0.1
        (1, 1, 0.0, 0.0, 1),  # right: brakes, and the brake head says so
        (1, 1, 0.0, 0.5, 0),  # wrong: P_to 0.4 (it does not ask for the takeover)
        (1, 0, 0.0, 0.5, 0),  # not an intervention frame
        (2, 1, -0.5, 0.2, 0),  # right
        (3, 0, 0.0, 0.5, 0),
    ]
    preds = {
        "steer": torch.tensor([0.05, 0.05, 0.0, 0.0, 0.0, -0.45, 0.9]),
        "throttle": torch.tensor([0.4, 0.5, 0.1, 0.5, 0.5, 0.3, 0.5]),
        "brake_logit": torch.tensor([-1.0, -1.0, 2.0, -1.0, -1.0, -1.0, -1.0]),
        "to_logit": torch.tensor([2.0, 2.0, 2.0, math.log(0.4 / 0.6), 3.0, 1.0, 3.0]),
    }
    loader = DataLoader(_rows(labels), batch_size=3)
    r = evaluate_da(_Scripted(preds), loader, torch.device("cpu"))
    assert r["val_intervention_frames"] == 5
    assert r["val_da"] == pytest.approx(100 * (2 / 4 + 1 / 1) / 2)  # 75.0 per trajectory
    assert r["val_da_frames"] == pytest.approx(100 * 3 / 5)  # 60.0 pooled
    err = [
        (abs(p - a[2]) + abs(t - a[3])) / 2
        for p, t, a in zip(preds["steer"].tolist(), preds["throttle"].tolist(), labels, strict=True)
    ]
    assert r["val_action_error"] == pytest.approx(sum(err) / len(err))
    none = evaluate_da(
        _Scripted(preds), DataLoader(_rows([(1, 0, 0, 0, 0)]), batch_size=1), torch.device("cpu")
    )
    assert none["val_da"] is None and none["val_da_frames"] is None


def test_learning_rate_warms_up_then_decays_to_zero():
    base, total, warm = 7.5e-4, 100, 10
    assert lr_at(0, total, warm, base) == pytest.approx(base / 10)
    assert lr_at(4, total, warm, base) == pytest.approx(base / 2)
    assert lr_at(9, total, warm, base) == pytest.approx(base)
    assert lr_at(10, total, warm, base) == pytest.approx(base)  # the cosine starts at the top
    assert lr_at(55, total, warm, base) == pytest.approx(base / 2)  # halfway down
    assert lr_at(99, total, warm, base) == pytest.approx(
        base * 0.5 * (1 + math.cos(math.pi * 89 / 90))
    )
    assert lr_at(100, total, warm, base) == pytest.approx(0.0, abs=1e-12)
    lrs = [lr_at(s, total, warm, base) for s in range(warm, total + 1)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:], strict=False))


class _Items(Dataset):
    def __init__(self, n: int, seed: int) -> None:
        b = _batch(n, seed=seed)
        b["episode"] = torch.arange(n) % 3
        self.items = [{k: v[i] for k, v in b.items()} for i in range(n)]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


def _round(seed: int):
    cfg = TrainConfig(model=MobcConfig(**SMALL), epochs=2, batch_size=8, seed=seed)
    return train_round(cfg, (_Items(24, 0), _Items(12, 1)))


def test_a_round_is_pure_and_seeded():
    a, b, c = _round(0), _round(0), _round(1)
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)  # same seed: the same weights
    assert any(not torch.equal(sa[k], sc[k]) for k in sa if sa[k].is_floating_point())
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b.history]
    # The logged lr is the schedule's value at the last step of each epoch (3 steps/epoch).
    steps = 3
    for e, h in enumerate(a.history):
        assert h["lr"] == pytest.approx(lr_at((e + 1) * steps - 1, 2 * steps, 1 * steps, 7.5e-4))


def test_on_epoch_reports_each_epoch_and_stop_cancels_within_a_batch():
    import threading

    from trainer.train import RoundStopped

    rows = []
    cfg = TrainConfig(model=MobcConfig(**SMALL), epochs=2, batch_size=8, seed=0)
    res = train_round(cfg, (_Items(24, 0), _Items(12, 1)), on_epoch=rows.append)
    assert [r["epoch"] for r in rows] == [1, 2] and rows == res.history
    assert {r["epochs"] for r in rows} == {2}  # the live round's ETA needs it (round_queue)
    stop = threading.Event()
    stop.set()
    with pytest.raises(RoundStopped, match="epoch 1 of 2"):
        train_round(cfg, (_Items(24, 0), _Items(12, 1)), stop=stop)


def test_library_code_leaves_torch_threads_alone():
    torch.set_num_threads(1)
    _round(0)
    assert torch.get_num_threads() == 1
