"""Datasets for DAgger-style training: D_Init, D_IA, D_Dep and D_EH, as frame references.

* **D_Init**: frames of expert drives (``hilobc collect --agent expert``), no supervisor;
  clean drives, or drives with steering-noise injection (``--noise``, mode ``'dart'``), whose
  frames are labelled with the expert's own action ``a_base`` (sim/hil/noise.py).
* **D_IA**: intervention frames (prompt or manual): the corrective pairs; frames that the live
  server's deadman braked (no input came) are not corrections and are left out. A reviewer's
  relabelled spans (:class:`storage.models.Relabel`, "should have intervened here") add their
  uncorrected frames as type ``relabel``: P_to positives, labelled with the reviewer's action
  (a command alone trains P_to only: no action was demonstrated).
* **D_Dep** (deployment frames): frames of *supervised* drives of a base agent (with or without
  MOBC). Those where no one intervened, at least :data:`NEGATIVE_MARGIN` frames before a
  takeover, are P_to's negatives. The :data:`LEAD_UP_FRAMES` just before each takeover are
  P_to's **positives** (the supervisor's look-ahead already saw the failure coming there; the
  paper's 1:4 is intervention frames against frames where the agent drives without
  intervention); the frames between the two windows train nothing.
* **D_EH** = D_Init U D_IA U D_Dep (DAgger aggregation). The P_to side (positives: D_IA and the
  lead-ups; negatives: D_Dep) is balanced to about **1 : 4** by oversampling the short side;
  D_Init rides along for the action heads, capped at ``init_share`` of the deployment side so
  a 190K-frame D_Init does not drown the few thousand deployment frames.

**What trains what.**

| frames | action heads (steer, throttle, brake regression; brake decision) | takeover head (P_to) |
| --- | --- | --- |
| D_Init (expert, unsupervised; noise-injected drives labelled with ``a_base``) | yes: the expert's action | **no** (``to_mask`` = 0): the expert's distribution is not the base agent's |
| D_IA (interventions) | yes: ``a_human`` (weight ``iv_weight``), except segments that end in a collision | positive (I_human = 1) |
| D_IA type ``relabel`` (a reviewer's span, frames nobody corrected live) | yes with the reviewer's action; no with a command alone | positive |
| lead-up: the :data:`LEAD_UP_FRAMES` before a takeover | no | positive |
| D_Dep (supervised, no intervention, away from takeovers) | **no** (``act_mask`` = 0): the base agent's own action is not a demonstration | negative |
| the margin between the lead-up and the negatives | no | no (not in any set) |

So the action heads learn only from the expert and the humans, never from a base agent's
mistakes, and P_to learns, on the base agent's own drives, where the supervisor steps in (or is
about to) against where it lets the agent drive.

**Augmentation**: every sample of either class is flipped with probability 1/2 and rotated with
probability 1/2, and repeats of oversampled samples are drawn the same way: when only one class
is mirrored, "mirrored scene => takeover" is a free cue for the takeover head.

The flip and rotation themselves, and the streaming torch Dataset that serves these sets
(:class:`trainer.dataset.FrameWindowDataset`), are the trainer's: this module holds no torch.
Train/validation split by episode, never by frame (:func:`split_by_episode`), keyed by what
each drive is rather than by its id (:func:`episode_keys`): parallel drives get ids in a racy
order.

**Aborted and failed episodes** (``Episode.status``, :mod:`storage.lifecycle`): their committed
frames are kept in every set above: each is a complete, valid (state, action) pair, and a
correction a human made before a crash is still a correction. They are never *scored drives*:
their ds/rc/is stay null, evaluation and benchmarks read only ``finished`` episodes
(:func:`scored_episodes`), and a training round records in its dataset snapshot how many
episodes of each status it used (``episode_status``).
"""

from __future__ import annotations

import bisect
import hashlib
from dataclasses import dataclass, replace

import numpy as np
from sqlalchemy import Engine, select

from storage.models import RELABEL, Episode, Frame, Relabel, SupervisionEvent

TARGET_RATIO = 4.0
"""Non-intervention samples per intervention sample in D_EH."""


LEAD_UP_FRAMES = 22
"""Frames (1.5 s at 15 Hz) before each takeover that are P_to positives (module docstring)."""


NEGATIVE_MARGIN = 45
"""Frames (3 s) before a takeover that are never P_to negatives: the lead-up and a margin
beyond it."""


PRE_TAKEOVER_FRAMES = 15
"""The second before a takeover (``bench/loop_gain.py`` reports P_to there)."""


INIT_SHARE = 1.0
"""D_Init samples per deployment-side sample in D_EH, at most."""


@dataclass(frozen=True)
class SampleRef:
    """One training sample: a frame (the last of its window) and its augmentation."""

    frame_id: int
    episode_id: int
    index: int
    flip: bool = False
    rotate_deg: float = 0.0
    label_base: bool = False
    """Label a non-intervention frame with ``a_base`` instead of ``a_exec``: frames of
    noise-injected expert drives (episode mode ``'dart'``), whose executed steer carries a
    perturbation that is not the expert's."""
    act_label: bool = True
    """Whether the frame's action trains the action heads (False for D_Dep: P_to only)."""
    relabel: tuple[float, float, float] | None = None
    """A reviewer's corrective action for this frame (a relabelled span, type ``relabel``)."""
    relabelled: bool = False
    """The frame is in a relabelled span: a P_to positive (I_human = 1)."""
    lead_up: bool = False
    """The frame is in the lead-up before a takeover: a P_to positive without an action."""
    to_label: bool = True
    """Whether the frame trains the takeover head (False for D_Init)."""


def _frames_index(engine: Engine, where) -> list[tuple[int, int, int, str, bool]]:
    with engine.connect() as c:
        q = (
            select(
                Frame.id, Frame.episode_id, Frame.index, Frame.intervention, Episode.mode == "dart"
            )
            .join(Episode)
            .where(where)
        )
        return [(r[0], r[1], r[2], r[3], bool(r[4])) for r in c.execute(q.order_by(Frame.id)).all()]


def d_init(engine: Engine) -> list[tuple[int, int, int, str, bool]]:
    """(frame id, episode id, index, intervention, label_base) of expert, unsupervised frames
    (clean or noise-injected drives)."""
    return _frames_index(engine, (Episode.agent == "expert") & (Episode.supervisor.is_(None)))


def deadman_spans(engine: Engine) -> dict[int, list[tuple[int, int]]]:
    """Per episode, the frame spans ``[start, end)`` the live server's deadman braked: from a
    ``deadman`` event to the next ``rearm`` or ``reset`` (or the episode's end). The car was
    stopped because no input came: no one demonstrated anything there."""
    with engine.connect() as c:
        rows = c.execute(
            select(SupervisionEvent.episode_id, SupervisionEvent.frame, SupervisionEvent.event)
            .where(SupervisionEvent.event.in_(("deadman", "rearm", "reset")))
            .order_by(SupervisionEvent.episode_id, SupervisionEvent.id)
        ).all()
    out: dict[int, list[tuple[int, int]]] = {}
    open_at: dict[int, int] = {}
    for ep, frame, ev in rows:
        if ev == "deadman":
            open_at.setdefault(ep, frame)
        elif ep in open_at:
            out.setdefault(ep, []).append((open_at.pop(ep), frame))
    for ep, start in open_at.items():
        out.setdefault(ep, []).append((start, 2**62))
    return out


def corrections_since(engine: Engine, after_frame_id: int) -> int:
    """Intervention frames recorded after frame id ``after_frame_id``, less those a live
    deadman braked (:func:`deadman_spans`): what the capacity trigger counts. A deadman stop is
    no correction, and its frames are left out of D_IA, so it must not start a round."""
    with engine.connect() as c:
        rows = c.execute(
            select(Frame.episode_id, Frame.index).where(
                Frame.id > after_frame_id, Frame.intervention != "none"
            )
        ).all()
    if not rows:
        return 0
    spans = deadman_spans(engine)
    return sum(not any(a <= i < b for a, b in spans.get(ep, ())) for ep, i in rows)


def relabel_labels(engine: Engine) -> dict[int, tuple[float, float, float] | None]:
    """Frame id -> the reviewer's corrective action (None: a command only) of every frame in a
    relabelled span that nobody corrected live (the newest relabel of a frame wins)."""
    with engine.connect() as c:
        marks = c.execute(
            select(Relabel.episode_id, Relabel.start, Relabel.end, Relabel.action).order_by(
                Relabel.id
            )
        ).all()
        out: dict[int, tuple[float, float, float] | None] = {}
        for ep, start, end, action in marks:
            ids = c.execute(
                select(Frame.id).where(
                    Frame.episode_id == ep,
                    Frame.index >= start,
                    Frame.index < end,
                    Frame.intervention == "none",
                )
            ).scalars()
            a = None if action is None else (float(action[0]), float(action[1]), float(action[2]))
            out.update(dict.fromkeys(ids, a))
    return out


def d_ia(engine: Engine) -> list[tuple[int, int, int, str, bool]]:
    """Intervention frames (minus the frames a live deadman braked: :func:`deadman_spans`),
    and the uncorrected frames of relabelled spans as type ``relabel``."""
    rows = _frames_index(engine, Frame.intervention != "none")
    marked = relabel_labels(engine)
    if marked:
        rows += [
            (r[0], r[1], r[2], RELABEL, r[4])
            for r in _frames_index(engine, Frame.id.in_(sorted(marked)))
        ]
        rows.sort()
    spans = deadman_spans(engine)
    if not spans:
        return rows
    return [r for r in rows if not any(a <= r[2] < b for a, b in spans.get(r[1], ()))]


def d_dep(
    engine: Engine, margin: int = NEGATIVE_MARGIN, lead_up: int = LEAD_UP_FRAMES
) -> tuple[list[tuple[int, int, int, str, bool]], list[tuple[int, int, int, str, bool]]]:
    """(negatives, lead-ups) of supervised drives: non-intervention frames at least ``margin``
    frames before any takeover, and the ``lead_up`` non-intervention frames just before each
    takeover (module docstring)."""
    if lead_up > margin:
        raise ValueError("the lead-up window must lie inside the negative margin")
    rows = _frames_index(engine, Episode.supervisor.is_not(None))
    by_ep: dict[int, list[tuple[int, int, int, str, bool]]] = {}
    for r in rows:
        by_ep.setdefault(r[1], []).append(r)
    cleared = _cleared_views(engine)
    neg, up = [], []
    for ep, ep_rows in by_ep.items():
        iv_idx = {r[2] for r in ep_rows if r[3] != "none"}
        starts = [i for i in iv_idx if i - 1 not in iv_idx]
        near = {k for st in starts for k in range(st - margin, st)}
        ups = {k for st in starts for k in range(st - lead_up, st)}
        gone = cleared.get(ep, ())
        neg += [r for r in ep_rows if r[3] == "none" and r[2] not in near
                and not _window_cleared(gone, r[2])]  # fmt: skip
        up += [r for r in ep_rows if r[3] == "none" and r[2] in ups]
    return sorted(neg), sorted(up)


def _cleared_views(engine: Engine) -> dict[int, list[int]]:
    """Per supervised episode, the sorted indexes of frames whose views retention cleared
    (:mod:`storage.retention`)."""
    with engine.connect() as c:
        rows = c.execute(
            select(Frame.episode_id, Frame.index).join(Episode)
            .where(Episode.supervisor.is_not(None), Frame.img_left.is_(None))
            .order_by(Frame.episode_id, Frame.index)
        ).all()  # fmt: skip
    out: dict[int, list[int]] = {}
    for ep, idx in rows:
        out.setdefault(ep, []).append(idx)
    return out


def _window_cleared(gone: list[int], index: int) -> bool:
    """A cleared frame among the :data:`storage.retention.MAX_WINDOW` frames up to ``index``."""
    from storage.retention import MAX_WINDOW

    if not gone:
        return False
    k = bisect.bisect_left(gone, index - MAX_WINDOW + 1)
    return k < len(gone) and gone[k] <= index


def crashed_segments(engine: Engine, after: int = 15) -> set[tuple[int, int]]:
    """``(episode, frame index)`` of the intervention frames whose segment ends in a collision
    (one during it, or within ``after`` frames of its end): a demonstration that crashed is not
    one to imitate."""
    with engine.connect() as c:
        eps = c.execute(
            select(Episode.id, Episode.infractions).where(Episode.supervisor.is_not(None))
        ).all()
        out: set[tuple[int, int]] = set()
        for ep, infs in eps:
            hits = [int(i["frame"]) for i in (infs or []) if str(i.get("type", "")).startswith(
                "collision")]  # fmt: skip
            if not hits:
                continue
            idx = sorted(c.execute(select(Frame.index).where(
                Frame.episode_id == ep, Frame.intervention != "none")).scalars())  # fmt: skip
            seg: list[int] = []
            for k in [*idx, None]:
                if seg and (k is None or k != seg[-1] + 1):
                    if any(seg[0] <= h <= seg[-1] + after for h in hits):
                        out.update((ep, i) for i in seg)
                    seg = []
                if k is not None:
                    seg.append(k)
    return out


def scored_episodes(engine: Engine) -> list[tuple[int, str, str, float, float, float]]:
    """``(id, route, agent, ds, rc, is)`` of the finished episodes: the only scored drives."""
    with engine.connect() as c:
        q = (
            select(Episode.id, Episode.route, Episode.agent, Episode.ds, Episode.rc, Episode.is_)
            .where(Episode.status == "finished")
            .order_by(Episode.id)
        )
        return [tuple(r) for r in c.execute(q).all()]  # type: ignore[misc]


def refs_of(rows: list[tuple[int, int, int, str, bool]]) -> list[SampleRef]:
    """Plain (un-augmented) sample refs of index rows."""
    return [SampleRef(r[0], r[1], r[2], label_base=r[4]) for r in rows]


def _plain(
    engine: Engine, episodes: set[int] | None, deployment: bool = True
) -> tuple[list[SampleRef], list[SampleRef], list[SampleRef]]:
    """Un-augmented (P_to negatives of D_Dep, P_to positives: D_IA and the lead-ups, D_Init's
    action-only frames), each frame once (module docstring's table)."""
    init = d_init(engine)
    ia = d_ia(engine)
    dep, ups = d_dep(engine) if deployment else ([], [])
    if episodes is not None:
        init = [r for r in init if r[1] in episodes]
        ia = [r for r in ia if r[1] in episodes]
        dep = [r for r in dep if r[1] in episodes]
        ups = [r for r in ups if r[1] in episodes]
    seen = {r[0] for r in ia}
    base = [replace(ref, to_label=False) for r, ref in zip(init, refs_of(init), strict=True)
            if r[0] not in seen and r[3] == "none"]  # fmt: skip
    seen |= {r.frame_id for r in base}
    non = [replace(r, act_label=False) for r in refs_of(dep) if r.frame_id not in seen]
    seen |= {r.frame_id for r in non}
    crashed = crashed_segments(engine) if ia else set()
    marked = relabel_labels(engine) if any(r[3] == RELABEL for r in ia) else {}
    iv = []
    for r, ref in zip(ia, refs_of(ia), strict=True):
        if r[3] == RELABEL:
            iv.append(replace(ref, relabelled=True, relabel=marked.get(r[0]),
                              act_label=marked.get(r[0]) is not None))  # fmt: skip
        else:
            iv.append(replace(ref, act_label=(r[1], r[2]) not in crashed))
    iv += [
        replace(r, lead_up=True, act_label=False) for r in refs_of(ups) if r.frame_id not in seen
    ]
    return non, iv, base


def _augmented(ref: SampleRef, rng: np.random.Generator) -> SampleRef:
    rot = float(rng.uniform(-3.0, 3.0)) if rng.random() < 0.5 else 0.0
    return replace(ref, flip=bool(rng.random() < 0.5), rotate_deg=rot)


def _balance(
    non: list[SampleRef], iv: list[SampleRef], seed: int, ratio: float,
    init: list[SampleRef] = (), init_share: float = INIT_SHARE,
) -> list[SampleRef]:  # fmt: skip
    """``non + iv`` oversampled to ``1 : ratio`` (P_to positives : negatives), plus up to
    ``init_share`` x that many D_Init samples; every sample of either class augmented alike."""
    rng = np.random.default_rng(seed)
    out = list(non) + list(iv)
    if iv and non:
        want_iv = int(round(len(non) / ratio))
        short, n_more = (iv, want_iv - len(iv)) if want_iv > len(iv) else (
            non, int(len(iv) * ratio) - len(non))  # fmt: skip
        out += [short[int(rng.integers(len(short)))] for _ in range(max(n_more, 0))]
    init = list(init)
    if init:
        cap = len(init) if not out else min(len(init), int(round(init_share * len(out))))
        pick = rng.choice(len(init), size=cap, replace=False) if cap < len(init) else range(cap)
        out += [init[int(i)] for i in pick]
    return [_augmented(r, rng) for r in out]


def d_eh(
    engine: Engine,
    seed: int = 0,
    ratio: float = TARGET_RATIO,
    episodes: set[int] | None = None,
    deployment: bool = True,
) -> list[SampleRef]:
    """D_Init U D_IA U D_Dep, balanced to ``1 : ratio`` (intervention : non-intervention);
    ``deployment=False`` leaves D_Dep out (the ablation)."""
    non, iv, init = _plain(engine, episodes, deployment)
    return _balance(non, iv, seed, ratio, init)


def episode_keys(engine: Engine) -> dict[int, str]:
    """A key per episode that says which drive it is, not when its row was written: station,
    agent, supervisor, route, traffic seed, and the how-manieth drive of that kind it is.

    Parallel drives (``evaluate`` with 2 workers, as every round deploys) get their ids in the
    order they happen to start, so a split hashed on the id put a different episode on the
    held-out side from one run to the next on the same drives (measured: session 21's and
    session 23's strong round 2, docs/measured.md); the key does not depend on that order."""
    with engine.connect() as c:
        rows = c.execute(
            select(Episode.id, Episode.station, Episode.agent, Episode.supervisor,
                   Episode.route, Episode.seed).order_by(Episode.id)
        ).all()  # fmt: skip
    seen: dict[tuple, int] = {}
    out = {}
    for ep, *kind in rows:
        k = tuple(kind)
        seen[k] = seen.get(k, -1) + 1
        out[int(ep)] = "|".join(map(str, (*kind, seen[k])))
    return out


def held_out_episodes(
    episodes: set[int], val_fraction: float, seed: int = 0, keys: dict[int, str] | None = None
) -> set[int]:
    """The validation side of a split by episode: each episode whose key (:func:`episode_keys`;
    its id where ``keys`` has none) hashes below ``val_fraction``, so an episode keeps its side
    as others are added; with two or more episodes, each side holds at least one (the lowest
    hash is held out, the highest trained on), so a small set still splits."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError("val_fraction must be in [0, 1)")
    keys = keys or {}

    def h(ep: int) -> float:
        # blake2b, not crc32: crc32 is linear, and keys that differ in a digit or two (routes
        # and seeds of one round) left none of 24 episodes below 0.2.
        d = hashlib.blake2b(f"{seed}:{keys.get(ep, ep)}".encode(), digest_size=8).digest()
        return int.from_bytes(d, "big") / 2**64

    hs = {ep: h(ep) for ep in episodes}
    val = {ep for ep, x in hs.items() if x < val_fraction}
    if val_fraction > 0 and len(hs) >= 2:
        if not val:
            val = {min(hs, key=hs.__getitem__)}
        elif len(val) == len(hs):
            val.discard(max(hs, key=hs.__getitem__))
    return val


def episode_folds(
    episodes: set[int], folds: int, seed: int = 0, keys: dict[int, str] | None = None
) -> dict[int, int]:
    """Each episode's fold in ``0 .. folds - 1``: the episodes ordered by a hash of their key
    (:func:`episode_keys`), dealt out in turn, so folds differ in size by one at most and an
    episode's fold depends on which drive it is, not on its id."""
    if folds < 1:
        raise ValueError("folds must be >= 1")
    keys = keys or {}

    def h(ep: int) -> bytes:  # salted apart from held_out_episodes' hash
        return hashlib.blake2b(f"fold:{seed}:{keys.get(ep, ep)}".encode(), digest_size=8).digest()

    return {ep: i % folds for i, ep in enumerate(sorted(episodes, key=h))}


def takeover_frames(engine: Engine, episodes: set[int]) -> list[SampleRef]:
    """The P_to frames of ``episodes`` (D_Dep's negatives, D_IA and the lead-ups), each once,
    un-augmented, at their natural ratio, in frame order: what a held-out set holds."""
    non, iv, _ = _plain(engine, episodes, True)
    return sorted(non + iv, key=lambda r: r.frame_id)


def split_by_episode(
    refs: list[SampleRef],
    val_fraction: float = 0.15,
    seed: int = 0,
    keys: dict[int, str] | None = None,
) -> tuple[list[SampleRef], list[SampleRef]]:
    """Train/validation split by episode, never by frame (:func:`held_out_episodes`)."""
    return _sides(refs, held_out_episodes({r.episode_id for r in refs}, val_fraction, seed, keys))


def _sides(refs: list[SampleRef], val_eps: set[int]) -> tuple[list[SampleRef], list[SampleRef]]:
    """(training, validation) refs: those of the ``val_eps`` episodes are held out."""
    return ([r for r in refs if r.episode_id not in val_eps],
            [r for r in refs if r.episode_id in val_eps])  # fmt: skip


def d_eh_split(
    engine: Engine,
    val_fraction: float = 0.2,
    seed: int = 0,
    ratio: float = TARGET_RATIO,
    episodes: set[int] | None = None,
    deployment: bool = True,
) -> tuple[list[SampleRef], list[SampleRef]]:
    """D_EH split by episode *before* balancing: the training side is balanced to
    ``1 : ratio`` with augmented repeats; the validation side holds each frame of D_EH's
    episodes once, un-augmented, at its natural ratio (so validation numbers are not
    computed on copies)."""
    non, iv, init = _plain(engine, episodes, deployment)
    # One held-out set over all three, so no episode has frames on both sides.
    eps = {r.episode_id for r in (*non, *iv, *init)}
    val_eps = held_out_episodes(eps, val_fraction, seed, episode_keys(engine))
    (train_non, val_non), (train_iv, val_iv), (train_init, val_init) = (
        _sides(refs, val_eps) for refs in (non, iv, init))  # fmt: skip
    train = _balance(train_non, train_iv, seed, ratio, train_init)
    return train, sorted(val_non + val_iv + val_init, key=lambda r: r.frame_id)
