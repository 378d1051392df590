"""The processor shared by training and serving (``trainer.processor``): a frame recorded to the
database and read back by the training dataset gives the model exactly the input, and the P_to
and action, that the driving policy computes from the same render. No train/serve skew."""

import numpy as np
import pytest
import torch
from sqlalchemy import select

from sim.hil.episode import EpisodeSession
from storage.datasets import SampleRef
from storage.engine import make_engine
from storage.migrate import upgrade
from storage.models import Frame
from trainer.dataset import FrameWindowDataset
from trainer.model import Mobc, MobcConfig
from trainer.policy import MobcPolicy
from trainer.processor import ViewProcessor, brake_target, to_action
from workflow.recording import EpisodeRecorder, frame_row

CFG = MobcConfig(image_hw=(72, 128), window=2, d_model=32, layers=1, heads=2, dropout=0.0)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The expert's first 12 frames of tiny-00: their renders, and the same frames recorded."""
    url = f"sqlite:///{tmp_path_factory.mktemp('proc') / 'p.db'}"
    engine = make_engine(url)
    upgrade(engine)
    session = EpisodeSession("tiny-00", "expert", seed=3, cameras=True, max_steps=12)
    rec = EpisodeRecorder(engine)
    ep = rec.begin(route="tiny-00", agent="expert", mode="headless", seed=3)
    renders = []
    while (fr := session.step()) is not None:
        renders.append(fr.observation.cameras.views())
        assert rec.submit(frame_row(fr, ep))
    rec.finish(session.result())
    with engine.connect() as c:
        rows = c.execute(select(Frame.id, Frame.index).where(Frame.episode_id == ep)
                         .order_by(Frame.index)).all()  # fmt: skip
    refs = [SampleRef(fid, ep, ix) for fid, ix in rows]
    assert len(refs) == len(renders) == 12
    return url, refs, renders


def test_the_dataset_and_the_policy_give_the_model_the_same_pixels(recorded):
    url, refs, renders = recorded
    ds = FrameWindowDataset(url, refs, window=1, image_hw=CFG.image_hw)
    proc = ViewProcessor(CFG.image_hw)
    for ref, views in zip(refs, renders, strict=True):
        served = proc.from_render(views)  # (3, h, w, 3) RGB
        trained = ds[refs.index(ref)]["images"][0].numpy().transpose(0, 2, 3, 1)
        assert served.shape == (3, 72, 128, 3) and served.dtype == np.uint8
        assert np.array_equal(served, trained)
    # Not trivially equal: the raw render, area-resized (the old serving path), differs.
    import cv2

    raw = np.stack([cv2.resize(v, (128, 72), interpolation=cv2.INTER_AREA)
                    for v in renders[0]])[..., ::-1]  # fmt: skip
    assert np.abs(raw.astype(int) - proc.from_render(renders[0]).astype(int)).mean() > 0.1


def test_the_policy_drives_on_the_dataset_s_input(recorded):
    url, refs, renders = recorded
    torch.manual_seed(0)
    model = Mobc(CFG).eval()
    ds = FrameWindowDataset(url, refs, window=CFG.window, image_hw=CFG.image_hw)
    policy = MobcPolicy(model)
    for i in (0, 1, 2):
        a, p_to, _ = policy.act_arrays(renders[i], np.zeros(12), np.zeros(8))
        item = ds[i]  # the window the policy holds: frames i-1, i (the first frame repeated)
        with torch.no_grad():
            out = model.predict(item["images"][None], torch.zeros(1, CFG.window, 12),
                                torch.zeros(1, 8))  # fmt: skip
        assert p_to == pytest.approx(float(torch.sigmoid(out["to_logit"][0])), abs=1e-6)
        s, t, b = to_action(float(out["steer"][0]), float(out["throttle"][0]),
                            float(out["brake"][0]), float(torch.sigmoid(out["brake_logit"][0])))  # fmt: skip
        assert (a.steer, a.throttle, a.brake) == pytest.approx(
            (np.clip(s, -1, 1), np.clip(t, 0, 1), np.clip(b, 0, 1)), abs=1e-6
        )


def test_brake_target_and_action_share_the_threshold():
    assert brake_target([0.0, 0.0, 0.06]) == 1.0 and brake_target([0.0, 0.3, 0.05]) == 0.0
    assert to_action(0.1, 0.4, 0.01, 0.7) == (0.1, 0.0, 0.05)  # the decision fires: >= threshold
    assert to_action(0.1, 0.4, 0.3, 0.2) == (0.1, 0.4, 0.0)


def test_a_size_that_half_scale_does_not_give_is_area_resized():
    rng = np.random.default_rng(0)
    views = [rng.integers(0, 255, (144, 256, 3), dtype=np.uint8) for _ in range(3)]
    assert ViewProcessor((36, 64)).from_render(views).shape == (3, 36, 64, 3)
    assert ViewProcessor(None).from_render(views).shape == (3, 144, 256, 3)
    with pytest.raises(ValueError):
        ViewProcessor((0, 64))
