"""Epistemic uncertainty out of distribution (trainer.bayes): a MOBC trained and Bayes-updated
on clear-noon frames of three routes is more uncertain where its state feature leaves the span
of the training frames' features, and the mean-field spreads alone cannot tell.

Not asserted, because it does not hold (measured by bench/uncertainty_ood.py, README "The
Bayesian update"): the same scenes at a rainy night (a weather absent from training) score like
clear noon; the feature of this small MOBC barely moves with the weather's look, so no estimate
built on it can flag the weather. Input shifts it does register (noise on every camera, route
targets of another geometry) raise the uncertainty only 1.1-1.5x, not reliably enough to pin."""

from collections import deque
from dataclasses import replace

import numpy as np
import pytest
import torch

from sim.hil.episode import EpisodeSession
from sim.road.routes import get_route
from sim.world.conditions import Condition
from trainer.bayes import BayesConfig, bayes_update
from trainer.cvae import CvaeConfig
from trainer.losses import mobc_loss
from trainer.model import Mobc, MobcConfig
from trainer.processor import ViewProcessor, brake_target

CLEAR = Condition("Clear", "Noon")
ROUTES = ("tiny-00", "tiny-01", "tiny-03")
CFG = MobcConfig(d_model=32, layers=2, heads=2, image_hw=(36, 64))


def _drive(rid: str, cond: Condition, seed: int, frames: int = 90) -> list:
    """(views BGR, motion, targets, executed action) per frame of the expert on ``rid``,
    rendered under ``cond`` (the privileged expert drives the same whatever the weather)."""
    r = get_route(rid)
    r = replace(r, spec=replace(r.spec, condition=cond))
    s = EpisodeSession(r, "expert", seed=seed, cameras=True, max_steps=frames)
    return [(rec.observation.cameras.views(), rec.observation.motion.as_vector(),
             np.asarray(rec.observation.plan.targets, np.float32), rec.a_exec)
            for rec in iter(s.step, None)]  # fmt: skip


class _Windows(torch.utils.data.Dataset):
    """FrameWindowDataset-shaped items built in memory from driven frames."""

    def __init__(self, episodes: list[list]) -> None:
        self.items = []
        for ep in episodes:
            win: deque = deque(maxlen=CFG.window)
            mot: deque = deque(maxlen=CFG.window)
            for views, motion, targets, a in ep:
                rgb = (
                    ViewProcessor(CFG.image_hw).from_render(views).transpose(0, 3, 1, 2)
                )  # (3, 3, h, w)
                win.append(torch.from_numpy(np.ascontiguousarray(rgb)))
                mot.append(torch.as_tensor(motion, dtype=torch.float32))
                while len(win) < CFG.window:
                    win.appendleft(win[0])
                    mot.appendleft(mot[0])
                act = torch.tensor([a.steer, a.throttle, a.brake], dtype=torch.float32)
                self.items.append({
                    "images": torch.stack(list(win)), "motion": torch.stack(list(mot)),
                    "targets": torch.from_numpy(targets), "action": act,
                    "brake": torch.tensor(brake_target(act)),
                    "intervention": torch.tensor(0.0), "act_mask": torch.tensor(1.0),
                })  # fmt: skip

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


@pytest.fixture(scope="module")
def updated() -> tuple[Mobc, _Windows]:
    """pi_0 trained on clear-noon frames of three routes, then one Bayesian round on them."""
    torch.manual_seed(0)
    train = _Windows([_drive(r, CLEAR, seed=0) for r in ROUTES])
    model = Mobc(CFG)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    loader = torch.utils.data.DataLoader(train, batch_size=32, shuffle=True)
    model.train()
    for _ in range(12):
        for b in loader:
            loss, _ = mobc_loss(model.predict(b["images"], b["motion"], b["targets"]), b)
            opt.zero_grad()
            loss.backward()
            opt.step()
    model, _, metrics = bayes_update(
        model, train, BayesConfig(epochs=2, cvae=CvaeConfig(epochs=20))
    )
    assert model.head_covariance is not None and metrics["samples"] == len(train)
    return model, train


@pytest.mark.slow
def test_uncertainty_is_higher_off_the_training_features(updated):
    """Inputs whose state feature leaves the span of the training frames' features are more
    uncertain than the training frames; the farther, the more. The mean-field spreads alone
    cannot tell (the reason for the head's covariance)."""
    from trainer.bayes import cache_tokens, head_uncertainty

    updated, train = updated
    with torch.no_grad():
        z = updated.tail(cache_tokens(updated, train, None)["tokens"])  # at the posterior mean
    mean = z.mean(0)
    _, s, vt = torch.linalg.svd(z - mean, full_matrices=False)
    spread = float(s[0]) / len(z) ** 0.5  # the training features' largest standard deviation
    post, cov = updated.posterior_std, updated.head_covariance
    u_train = head_uncertainty(updated, post, z, cov).mean()
    # Move the mean feature along the directions the training frames least varied in.
    far = [mean + k * spread * vt[-4:] for k in (1.0, 2.0)]
    u_far = [head_uncertainty(updated, post, f, cov).mean() for f in far]
    assert float(u_far[0]) > 1.5 * float(u_train), (float(u_far[0]), float(u_train))
    assert float(u_far[1]) > float(u_far[0])
    # The same displacement along the best-covered direction costs far less.
    near = mean + 2.0 * spread * vt[:1]
    assert float(head_uncertainty(updated, post, near, cov).mean()) < float(u_far[1]) / 2
    mf_train = head_uncertainty(updated, post, z).mean()
    mf_far = head_uncertainty(updated, post, far[0]).mean()
    assert float(mf_far / mf_train) < float(u_far[0] / u_train) - 0.3
