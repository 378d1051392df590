"""Review services: relabelled spans enter D_IA (type ``relabel``) with the reviewer's label,
bad requests say why; replaying a recorded frame gives its views and numbers as they were."""

import pytest
import torch

from storage.datasets import d_ia
from storage.engine import make_engine
from storage.migrate import upgrade
from trainer.dataset import FrameWindowDataset
from workflow.recording import record_route


def test_relabelled_span_enters_d_ia_with_the_reviewers_label(tmp_path):
    """A reviewer marks frames nobody corrected as "should have intervened": they enter D_IA as
    type ``relabel`` (P_to positives) with the reviewer's action, leave D_Dep, and the recorded
    frames are untouched; a command-only relabel trains P_to, not the action heads."""
    from storage.datasets import RELABEL, _plain, d_dep
    from workflow.review import NotFound, ReviewError, relabel, relabels

    e = make_engine(f"sqlite:///{tmp_path / 'rl.db'}")
    upgrade(e)
    ep = record_route(e, "tiny-02", "weak", supervisor="experienced", cameras=True)["episode_id"]
    before = d_ia(e)
    live_idx = {r[2] for r in before}
    free = [i for i in range(200) if i not in live_idx and i + 1 not in live_idx][:1][0]
    span = [i for i in range(free, free + 10) if i not in live_idx]
    out = relabel(e, ep, free, free + 10, "ana", action=(0.3, 0.0, 0.8))
    assert out["frames"] == len(span) > 0 and out["reviewer"] == "ana"
    after = d_ia(e)
    got = {r[2]: r[3] for r in after}
    assert all(got[i] == RELABEL for i in span)
    assert len(after) == len(before) + len(span)
    non, iv, _ = _plain(e, None)
    assert {r[2] for r in d_dep(e)[0]} & set(span)  # supervised frames nobody corrected live...
    assert not {r.index for r in non} & set(span)  # ...but none stays a P_to negative
    refs = [r for r in iv if r.relabelled]
    assert sorted(r.index for r in refs) == span
    ds = FrameWindowDataset(e.url.render_as_string(hide_password=False), refs, window=1)
    item = ds[0]
    assert float(item["intervention"]) == 1.0 and float(item["act_mask"]) == 1.0
    assert torch.allclose(item["action"], torch.tensor([0.3, 0.0, 0.8]))
    # A command alone: P_to positive, no action label.
    relabel(e, ep, span[0], span[0] + 1, "bo", command="slow down")
    _, iv, _ = _plain(e, None)
    r0 = next(r for r in iv if r.index == span[0])
    item = FrameWindowDataset(e.url.render_as_string(hide_password=False), [r0], window=1)[0]
    assert float(item["intervention"]) == 1.0 and float(item["act_mask"]) == 0.0
    assert [r["reviewer"] for r in relabels(e, ep)] == ["ana", "bo"]
    # The recorded frames are as they were.
    from sqlalchemy import text

    with e.connect() as c:
        kinds = {k for (k,) in c.execute(text(
            f"SELECT intervention FROM frames WHERE episode_id={ep} AND \"index\" IN "
            f"({','.join(map(str, span))})"))}  # fmt: skip
    assert kinds == {"none"}
    # Bad requests say why.
    for kw, msg in (
        (dict(start=5, end=5, reviewer="a", action=(0, 0, 0)), "empty"),
        (dict(start=0, end=10**6, reviewer="a", action=(0, 0, 0)), "at most"),
        (dict(start=0, end=5, reviewer=" ", action=(0, 0, 0)), "reviewer"),
        (dict(start=0, end=5, reviewer="a"), "action"),
        (dict(start=0, end=5, reviewer="a", action=(2, 0, 0)), "steer"),
        (dict(start=0, end=5, reviewer="a", command="fly"), "did not understand"),
    ):
        with pytest.raises(ValueError, match=msg):
            relabel(e, ep, **kw)
    with pytest.raises(ReviewError, match="runs past"):
        relabel(e, ep, 890, 900, "a", action=(0, 0, 0))
    with pytest.raises(NotFound):
        relabel(e, ep + 99, 0, 5, "a", action=(0, 0, 0))


def test_replay_frame_is_the_recorded_frame(tmp_path):
    import numpy as np
    from sqlalchemy import text

    from workflow.review import NotFound, replay_frame

    e = make_engine(f"sqlite:///{tmp_path / 'rp.db'}")
    upgrade(e)
    ep = record_route(e, "tiny-02", "weak", supervisor="experienced", cameras=True)["episode_id"]
    with e.connect() as c:
        n, t30 = c.execute(text(
            f"SELECT (SELECT COUNT(*) FROM frames WHERE episode_id={ep}), time "
            f"FROM frames WHERE episode_id={ep} AND \"index\"=30")).one()  # fmt: skip
    f = replay_frame(e, ep, 30)
    assert (f.index, f.frames) == (30, n) and f.time == pytest.approx(t30)
    assert f.views is not None and len(f.views) == 3 and f.views[0].dtype == np.uint8
    assert f.views[0].shape[2] == 3 and not np.array_equal(f.views[0], f.views[2])
    assert f.speed > 0 and abs(f.x) + abs(f.y) > 0
    assert replay_frame(e, ep, 31).x != f.x or replay_frame(e, ep, 31).y != f.y  # it moves
    with pytest.raises(NotFound, match="no frame"):
        replay_frame(e, ep, n + 5)
    with pytest.raises(NotFound, match="no recorded frames"):
        replay_frame(e, ep + 7, 0)
