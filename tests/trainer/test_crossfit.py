"""The cross-fitted calibration (``TrainConfig.calibration_folds``, ``trainer.heads.cross_fit``):
each training episode's out-of-fold logits come from heads that never saw that episode, the
folds are dealt by drive, and the calibration is fitted on the pooled out-of-fold logits and
reported on the held-out episodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from tests.trainer.test_mobc import SMALL, _batch
from trainer.bayes import cache_tokens
from trainer.model import Mobc, MobcConfig
from trainer.train import TrainConfig

EPISODES = 6
PER_EPISODE = 10


class _Items(Dataset):
    """``EPISODES`` episodes of ``PER_EPISODE`` frames, every frame a P_to frame."""

    def __init__(self, seed: int = 0) -> None:
        n = EPISODES * PER_EPISODE
        b = _batch(n, seed=seed)
        b["episode"] = torch.arange(n) // PER_EPISODE
        b["to_mask"] = torch.ones(n)
        b["act_mask"] = torch.ones(n)
        self.items = [{k: v[i] for k, v in b.items()} for i in range(n)]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


def _config(**kw) -> TrainConfig:
    return TrainConfig(
        model=MobcConfig(**SMALL), freeze_trunk=True, calibration_folds=3, epochs=3,
        batch_size=8, lr=3e-3, **kw,
    )  # fmt: skip


def test_each_episodes_logits_come_from_heads_that_never_saw_it():
    """Flip the takeover labels of episode 0's *training* samples: the out-of-fold logits of
    episode 0 do not move (its fold's heads never trained on it), those of the other folds
    do (their heads did)."""
    from trainer.heads import cross_fit

    cfg = _config()
    init = Mobc(cfg.model).state_dict()
    ds = _Items()
    model = Mobc(cfg.model)
    model.load_state_dict(init)
    cache = cache_tokens(model, ds, None, extra=("episode",))
    folds = {e: e % 3 for e in range(EPISODES)}
    a = cross_fit(cfg, init, cache, ds, folds)
    flipped = dict(cache)
    mine = cache["episode"] == 0
    flipped["intervention"] = torch.where(mine, 1 - cache["intervention"], cache["intervention"])
    b = cross_fit(cfg, init, flipped, ds, folds)
    assert len(a["logits"]) == EPISODES * PER_EPISODE and np.isfinite(a["logits"]).all()
    assert (a["fold"] == a["episodes"] % 3).all()
    own = a["fold"] == 0  # episode 0's fold: episodes 0 and 3
    np.testing.assert_array_equal(a["logits"][own], b["logits"][own])
    assert np.abs(a["logits"][~own] - b["logits"][~own]).max() > 1e-4
    # the natural labels, not the flipped training ones, are what the calibration fits
    np.testing.assert_array_equal(a["labels"], b["labels"])


def test_folds_are_dealt_by_drive_and_balanced():
    from storage.datasets import episode_folds

    keys = {i: f"route-{i % 7}|seed-{i // 7}" for i in range(23)}
    f = episode_folds(set(keys), 4, 0, keys)
    sizes = np.bincount(list(f.values()))
    assert sizes.max() - sizes.min() <= 1 and len(sizes) == 4
    # The same drives under other ids (parallel workers' racy order) keep their folds.
    perm = np.random.default_rng(1).permutation(23)
    moved = {int(perm[i]): keys[i] for i in range(23)}
    g = episode_folds(set(moved), 4, 0, moved)
    assert all(g[int(perm[i])] == f[i] for i in range(23))
    assert episode_folds(set(keys), 4, 1, keys) != f  # the seed reshuffles


def test_the_calibration_is_fitted_out_of_fold_and_reported_on_held_out_frames():
    from tests.trainer.test_calibration import _overconfident
    from trainer.calibration import calibrate_crossfit, fit_platt

    logits, y = _overconfident(4000, seed=5)
    oof = {"logits": logits[:3000], "labels": y[:3000],
           "episodes": np.arange(3000) % 12, "fold": np.arange(3000) % 12 % 4}  # fmt: skip
    held = {"logits": logits[3000:], "labels": y[3000:], "episodes": np.arange(1000) % 3}
    cal, rep = calibrate_crossfit(oof, held)
    assert cal == fit_platt(logits[:3000], y[:3000])
    assert rep["frames"] == 1000 and rep["episodes"] == 3 and rep["fit_frames"] == 3000
    assert rep["ece"] < 0.05 < rep["ece_raw"]
    c = rep["crossfit"]
    assert c["folds"] == 4 and c["episodes"] == 12 and c["frames"] == 3000
    assert abs(c["auroc"] - rep["auroc"]) < 0.05  # one head, so the two rank alike
    assert set(c["auroc_per_fold"]) == {0, 1, 2, 3}


@pytest.mark.parametrize(
    "kw", [{"calibration_folds": 1}, {"calibration_folds": 11}, {"calibration_folds": True},
           {"calibration_folds": 3, "freeze_trunk": False},
           {"calibration_folds": 3, "mode": "bayes"}],
)  # fmt: skip
def test_bad_fold_options_are_refused(kw):
    with pytest.raises(ValueError, match="calibration_folds"):
        TrainConfig(**({"freeze_trunk": True} | kw))
