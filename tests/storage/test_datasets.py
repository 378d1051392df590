"""D_Init / D_IA / D_EH, the flip augmentation's label symmetry, and the streaming Dataset."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from storage.datasets import SampleRef, d_eh, d_ia, d_init, split_by_episode
from storage.engine import make_engine
from storage.migrate import upgrade
from tests.storage.conftest import _fresh_pg, need_pg
from trainer.dataset import LATERAL_MOTION, FrameWindowDataset
from workflow.recording import record_route


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def db(request, tmp_path_factory):
    """The same recorded drives in SQLite and in the real PostgreSQL (.ci/run starts one)."""
    if request.param == "postgresql":
        need_pg()
        url = _fresh_pg()
    else:
        url = f"sqlite:///{tmp_path_factory.mktemp('ds') / 'ds.db'}"
    e = make_engine(url)
    upgrade(e)
    for rid in ("tiny-01", "tiny-03", "tiny-04"):
        record_route(e, rid, "expert", cameras=True)
    record_route(e, "tiny-02", "weak", supervisor="experienced", cameras=True)
    return url, e


def test_d_init_d_ia_and_balance(db):
    """P_to's side of D_EH (positives: interventions and lead-ups; negatives: supervised frames
    away from takeovers) is balanced 1 : 4; D_Init trains the action only; both classes are
    flipped alike (a flip only on positives would be a free cue for P_to)."""
    url, e = db
    init, ia = d_init(e), d_ia(e)
    assert init and ia
    assert all(r[3] != "none" for r in ia)
    refs = d_eh(e, seed=0)
    init_ids = {x[0] for x in init}
    pos = [r for r in refs if r.to_label and (r.frame_id in {x[0] for x in ia} or r.lead_up)]
    neg = [r for r in refs if r.to_label and r not in pos]
    assert pos and neg
    assert len(neg) / len(pos) == pytest.approx(4.0, rel=0.05)
    # D_Init frames train the action heads only; lead-ups train P_to only.
    assert all(not r.to_label and r.act_label for r in refs if r.frame_id in init_ids)
    assert sum(r.frame_id in init_ids for r in refs) > 0
    ups = [r for r in refs if r.lead_up]
    assert ups and all(r.to_label and not r.act_label for r in ups)
    # Supervised negatives never demonstrate an action.
    assert all(not r.act_label for r in neg)
    # The same augmentation for both classes: flip and rotation rates match within noise.
    for sel in (pos, neg):
        assert np.mean([r.flip for r in sel]) == pytest.approx(0.5, abs=0.1)
        assert np.mean([r.rotate_deg != 0 for r in sel]) == pytest.approx(0.5, abs=0.1)


def test_split_is_by_episode(db):
    _, e = db
    refs = d_eh(e)
    train, val = split_by_episode(refs, val_fraction=0.5, seed=1)
    assert {r.episode_id for r in train}.isdisjoint({r.episode_id for r in val})
    assert len(train) + len(val) == len(refs)


def _episodes_in_order(url: str, order: list[tuple[str, int]]) -> dict[tuple[str, int], int]:
    """Episode rows for ``(route, seed)`` drives, written in ``order``; their ids by drive."""
    from datetime import UTC, datetime

    from sqlalchemy.orm import Session

    from storage.models import Episode

    e = make_engine(url)
    upgrade(e)
    ids = {}
    with Session(e) as s:
        for route, seed in order:
            ep = Episode(route=route, agent="strong", supervisor="sim:experienced", mode="sim",
                         seed=seed, started_at=datetime.now(UTC), infractions={})  # fmt: skip
            s.add(ep)
            s.flush()
            ids[(route, seed)] = ep.id
        s.commit()
    return ids


def test_split_does_not_depend_on_the_order_parallel_drives_got_their_ids(tmp_path):
    """Two workers deploy a round's routes, so which drive gets which id is a race (it moved a
    long episode across the held-out line between two runs of the same round): the split keys
    each episode by the drive it is. Over a round's 24 keys, which differ in a digit or two,
    the hash still holds out about the fraction asked (crc32 held out none)."""
    from storage.datasets import episode_keys

    drives = [(f"s3/{g}-{i:02d}", 1000 * k + d) for k in (1, 2) for d in (0, 1)
              for g in ("long", "short", "tiny") for i in (0, 1)]  # fmt: skip
    a = _episodes_in_order(f"sqlite:///{tmp_path / 'a.db'}", drives)
    b = _episodes_in_order(f"sqlite:///{tmp_path / 'b.db'}", drives[::-1])
    assert a != b  # the same drives under other ids
    held = []
    for url, ids in ((tmp_path / "a.db", a), (tmp_path / "b.db", b)):
        keys = episode_keys(make_engine(f"sqlite:///{url}"))
        refs = [SampleRef(frame_id=i, episode_id=i, index=0) for i in ids.values()]
        _, val = split_by_episode(refs, val_fraction=0.2, seed=0, keys=keys)
        by_id = {v: k for k, v in ids.items()}
        held.append(sorted(by_id[r.episode_id] for r in val))
    assert held[0] == held[1]
    assert 2 <= len(held[0]) <= 9  # binomial(24, 0.2): 2..9 holds 98 % of draws
    # Many such keys: the held-out share is the fraction asked.
    keys = {i: f"None|strong|sim:experienced|s3/long-{i % 4:02d}|{1000 + i}|0" for i in range(2000)}
    refs = [SampleRef(frame_id=i, episode_id=i, index=0) for i in keys]
    _, val = split_by_episode(refs, val_fraction=0.2, seed=0, keys=keys)
    assert len(val) / len(refs) == pytest.approx(0.2, abs=0.03)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_a_small_set_of_episodes_still_splits(n):
    """A fifth of 2-5 episodes often hashes to nothing (or everything): each side then still
    gets one, the lowest hash held out, so a first small round trains instead of failing."""
    from storage.datasets import held_out_episodes

    for seed in range(20):
        val = held_out_episodes(set(range(1, n + 1)), 0.2, seed)
        assert 1 <= len(val) <= n - 1
    assert held_out_episodes({7}, 0.2) in (set(), {7})  # one episode cannot split
    assert held_out_episodes({1, 2, 3}, 0.0) == set()


def test_horizontal_flip_swaps_views_and_negates_every_lateral_quantity(db):
    url, e = db
    iv = d_ia(e)[5]
    ds = FrameWindowDataset(
        url, [SampleRef(iv[0], iv[1], iv[2]), SampleRef(iv[0], iv[1], iv[2], flip=True)], window=3
    )
    a, b = ds[0], ds[1]
    # Views: left <-> right swapped and each mirrored; middle mirrored.
    assert torch.equal(b["images"][:, 0], a["images"][:, 2].flip(-1))
    assert torch.equal(b["images"][:, 2], a["images"][:, 0].flip(-1))
    assert torch.equal(b["images"][:, 1], a["images"][:, 1].flip(-1))
    # Steering negated in the label and in a_base; throttle and brake unchanged.
    assert b["action"][0] == -a["action"][0] and torch.equal(b["action"][1:], a["action"][1:])
    assert b["a_base"][0] == -a["a_base"][0]
    # Every lateral motion quantity negated, the rest unchanged.
    lat = list(LATERAL_MOTION)
    other = [i for i in range(12) if i not in lat]
    assert torch.allclose(b["motion"][:, lat], -a["motion"][:, lat])
    assert torch.equal(b["motion"][:, other], a["motion"][:, other])
    assert a["intervention"] == 1.0


def test_dataset_items_and_workers(db):
    url, e = db
    refs = d_eh(e)[:64]
    ds = FrameWindowDataset(url, refs, window=4)
    item = ds[0]
    assert item["images"].shape == (4, 3, 3, 144, 256) and item["images"].dtype == torch.uint8
    assert float(item["images"].float().std()) > 5.0  # real camera views, not blank
    assert item["motion"].shape == (4, 12)
    n = 0
    for batch in DataLoader(ds, batch_size=16, num_workers=2):
        assert batch["images"].shape[0] <= 16
        n += batch["images"].shape[0]
    assert n == 64
    assert np.isfinite(batch["motion"].numpy()).all()


def test_batched_fetch_matches_single_items_and_pads_episode_start(db):
    url, e = db
    refs = d_eh(e)
    ds = FrameWindowDataset(url, refs, window=4)
    pick = [0, 7, len(refs) // 2, len(refs) - 1]
    batch = FrameWindowDataset(url, refs, window=4).__getitems__(pick)
    for i, b in zip(pick, batch, strict=True):
        a = ds[i]
        for k in a:
            assert torch.equal(a[k], b[k]), k
    # A window at an episode's first frame repeats that frame.
    first = next(r for r in refs if r.index == 0 and not r.flip and not r.rotate_deg)
    item = FrameWindowDataset(url, [first], window=4)[0]
    for t in range(3):
        assert torch.equal(item["images"][t], item["images"][3])
        assert torch.equal(item["motion"][t], item["motion"][3])


def test_half_scale_decode_matches_area_downscale(db):
    url, e = db
    refs = [r for r in d_eh(e) if not r.flip and not r.rotate_deg][:8]
    full = FrameWindowDataset(url, refs, window=1)
    half = FrameWindowDataset(url, refs, window=1, image_hw=(72, 128))
    odd = FrameWindowDataset(url, refs, window=1, image_hw=(60, 100))
    for i in range(len(refs)):
        f, h = full[i]["images"], half[i]["images"]
        assert h.shape == (1, 3, 3, 72, 128) and h.dtype == torch.uint8
        assert odd[i]["images"].shape == (1, 3, 3, 60, 100)
        pooled = torch.nn.functional.avg_pool2d(f[0].float(), 2)
        # libjpeg's half-scale decode is a low-pass downscale: within a few grey levels.
        assert float((pooled - h[0].float()).abs().mean()) < 4.0


def test_small_cache_never_loses_a_batch_frame(db):
    """Eviction keeps the frames the current batch needs (a tiny cache forces it every batch)."""
    url, e = db
    refs = [r for r in d_eh(e) if not r.flip and not r.rotate_deg]
    ref_ds = FrameWindowDataset(url, refs, window=4)
    small = FrameWindowDataset(url, refs, window=4, cache_frames=10)
    rng = np.random.default_rng(0)
    for _ in range(6):
        pick = rng.choice(len(refs), size=3, replace=False).tolist()
        for i, b in zip(pick, small.__getitems__(pick), strict=True):
            assert torch.equal(b["motion"], ref_ds[i]["motion"])
    # Consecutive frames of one episode: windows are distinct frames, oldest first.
    # Overlapping batches: the second needs frames the first cached plus new ones.
    from storage.datasets import refs_of

    refs = refs_of(d_init(e))  # every frame of each episode, in order
    run = [i for i, r in enumerate(refs) if r.episode_id == refs[0].episode_id][10:14]
    small = FrameWindowDataset(url, refs, window=4, cache_frames=6)
    small.__getitems__(run[:2])
    items = small.__getitems__(run[1:])
    s_vals = [float(it["motion"][-1, 2]) for it in items]
    assert torch.equal(items[-1]["motion"][1:, 2], torch.tensor(s_vals))
    assert len(set(s_vals)) == 3


def test_d_eh_split_balances_training_only_and_never_validates_on_copies(db):
    from storage.datasets import d_eh_split

    _, e = db
    n_ia = len(d_ia(e))
    seen_iv_in_val = False
    for seed in range(8):
        train, val = d_eh_split(e, val_fraction=0.5, seed=seed)
        assert {r.episode_id for r in train}.isdisjoint({r.episode_id for r in val})
        assert not any(r.flip or r.rotate_deg for r in val)
        assert len({r.frame_id for r in val}) == len(val)
        iv_val = {r.frame_id for r in val} & {x[0] for x in d_ia(e)}
        if iv_val:  # the supervised episode is on the validation side: all of it, once
            seen_iv_in_val = True
            assert len(iv_val) == n_ia
    assert seen_iv_in_val


@pytest.mark.slow
def test_a_smoke_training_round_reads_this_database(db, tmp_path):
    """The whole read path (index queries, batched window fetches, JPEG decode) under a real
    round, on SQLite and on PostgreSQL; the round and its model are registered."""
    from sqlalchemy import select

    from storage.models import ModelVersion, TrainingRound
    from workflow.training import run_training

    url, e = db
    out = run_training(
        url, role="pi0", epochs=1, max_samples=32, out_dir=str(tmp_path), progress=False
    )
    assert out["history"][0]["loss"] > 0 and out["dataset"]["set"] == "D_Init"
    with e.connect() as c:
        st = c.execute(
            select(TrainingRound.status).where(TrainingRound.id == out["round"])
        ).scalar()
        mv = c.execute(
            select(ModelVersion.status).where(ModelVersion.id == out["model_version"])
        ).scalar()
    assert st == "finished" and mv == "active"


def test_deployment_labels_lead_up_positives_and_margin_negatives(db):
    """Supervised frames without intervention (D_Dep) are P_to negatives with the action masked,
    but only NEGATIVE_MARGIN frames or more before a takeover; the LEAD_UP_FRAMES just before
    each takeover are P_to positives with no action; the frames between are in no set."""
    from sqlalchemy import select

    from storage.datasets import LEAD_UP_FRAMES, NEGATIVE_MARGIN, d_dep, refs_of
    from storage.models import Frame

    url, e = db
    ia = d_ia(e)
    sup_ep = {x[1] for x in ia}
    dep, ups = d_dep(e)
    assert dep and {r[1] for r in dep} <= sup_ep and all(r[3] == "none" for r in dep)
    with e.connect() as c:
        idx = c.execute(
            select(Frame.index, Frame.intervention).where(Frame.episode_id.in_(sup_ep))
        ).all()
    iv_idx = {i for i, k in idx if k != "none"}
    none_idx = {i for i, k in idx if k == "none"}
    starts = [i for i in iv_idx if i - 1 not in iv_idx]
    near = {k for st in starts for k in range(st - NEGATIVE_MARGIN, st)}
    lead = {k for st in starts for k in range(st - LEAD_UP_FRAMES, st)}
    assert starts and lead
    assert {r[2] for r in dep} == none_idx - near
    assert {r[2] for r in ups} == none_idx & lead
    refs = d_eh(e)
    dep_refs = [r for r in refs if not r.act_label and not r.lead_up and r.to_label]
    assert {r.frame_id for r in dep_refs} == {r[0] for r in dep}
    assert not {r.frame_id for r in dep_refs} & {x[0] for x in ia}
    up_refs = [r for r in refs if r.lead_up]
    assert {r.frame_id for r in up_refs} == {r[0] for r in ups}
    plain = [r for r in (dep_refs[:3] + up_refs[:1]) if True]
    plain = [SampleRef(r.frame_id, r.episode_id, r.index, act_label=r.act_label,
                       lead_up=r.lead_up) for r in plain]  # fmt: skip
    ds = FrameWindowDataset(url, plain + refs_of(ia)[:1] + refs_of(d_init(e))[:1], 2)
    items = [ds[i] for i in range(6)]
    assert all(it["act_mask"] == 0 and it["intervention"] == 0 for it in items[:3])
    assert items[3]["act_mask"] == 0 and items[3]["intervention"] == 1  # a lead-up frame
    assert items[4]["act_mask"] == 1 and items[4]["intervention"] == 1
    assert items[5]["act_mask"] == 1 and items[5]["intervention"] == 0
    assert all(r.act_label for r in d_eh(e, deployment=False) if not r.lead_up)


def test_route_targets_are_recorded_and_mirrored_by_the_flip(db):
    url, e = db
    iv = d_ia(e)[5]
    ds = FrameWindowDataset(
        url, [SampleRef(iv[0], iv[1], iv[2]), SampleRef(iv[0], iv[1], iv[2], flip=True)], window=2
    )
    a, b = ds[0], ds[1]
    assert a["targets"].shape == (8,) and float(a["targets"].abs().sum()) > 10.0
    assert torch.equal(b["targets"][0::2], a["targets"][0::2])  # forward unchanged
    assert torch.equal(b["targets"][1::2], -a["targets"][1::2])  # right negated


def test_frames_a_live_deadman_braked_are_not_corrections(tmp_path):
    """The live server records deadman braking as the supervisor's (the policy did not drive),
    but nobody demonstrated anything there: D_IA leaves the span deadman -> rearm out."""
    from sqlalchemy import insert

    from storage.datasets import deadman_spans
    from storage.engine import write_transaction
    from storage.models import SupervisionEvent

    e = make_engine(f"sqlite:///{tmp_path / 'dm.db'}")
    upgrade(e)
    ep = record_route(e, "tiny-02", "weak", supervisor="experienced", cameras=False)["episode_id"]
    before = d_ia(e)
    idx = sorted(r[2] for r in before)
    a, b = idx[2], idx[6]  # the deadman braked frames a..b-1
    rows = [
        {"episode_id": ep, "frame": a, "time": a / 15, "event": "deadman", "src": "manual",
         "dst": "deadman", "detail": None},
        {"episode_id": ep, "frame": b, "time": b / 15, "event": "rearm", "src": "deadman",
         "dst": "manual", "detail": None},
    ]  # fmt: skip
    write_transaction(e, lambda s: s.execute(insert(SupervisionEvent), rows))
    assert deadman_spans(e) == {ep: [(a, b)]}
    after = d_ia(e)
    assert sorted(r[2] for r in after) == [i for i in idx if not a <= i < b]
    assert len(before) - len(after) == sum(1 for i in idx if a <= i < b) > 0
