"""Datasets for DAgger-style training: D_Init, D_IA, D_EH, and a streaming torch Dataset.

* **D_Init**: frames of expert drives (``hilobc collect --agent expert``), no supervisor.
* **D_IA**: intervention frames (prompt or manual): the corrective pairs.
* **D_EH** = D_Init U D_IA (DAgger aggregation), balanced so that intervention : non-intervention
  samples are about **1 : 4**: the short side is oversampled, and every repeat of an
  intervention frame is augmented (horizontal flip and/or a small rotation), so repeats are not
  copies.

**Flip**: a horizontal flip mirrors the scene: the left and right views swap and each view is
mirrored, and every lateral quantity changes sign: steer in every action, and the motion state's
``lateral``, ``heading_error``, ``yaw_rate`` and ``steer`` (world ``x``/``y``/``heading`` are left
as they are; models use the route-relative ones). **Rotate**: all three views rotated by the same
small angle (+-3 degrees, camera roll); labels unchanged.

:class:`FrameWindowDataset` serves windows of ``window`` consecutive frames of one episode
(oldest first). It keeps only an index of ``(frame id, episode, index)`` in memory and fetches
frames from the database in chunks on demand, opening its own engine in each process, so it is
safe with DataLoader workers (no connection crosses a fork). Train/validation split by episode,
never by frame (:func:`split_by_episode`).
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from sqlalchemy import Engine, select
from torch.utils.data import Dataset

from storage.engine import make_engine
from storage.images import decode_jpeg
from storage.models import Episode, Frame

MOTION_FIELDS = (
    "speed", "accel", "s", "lateral", "x", "y", "heading", "heading_error", "yaw_rate", "steer", "throttle", "brake",
)  # fmt: skip
"""Mirror of ``sim.world.MOTION_FIELDS`` (storage imports nothing of ours)."""
LATERAL_MOTION = tuple(
    MOTION_FIELDS.index(f) for f in ("lateral", "heading_error", "yaw_rate", "steer")
)
TARGET_RATIO = 4.0
"""Non-intervention samples per intervention sample in D_EH."""


@dataclass(frozen=True)
class SampleRef:
    """One training sample: a frame (the last of its window) and its augmentation."""

    frame_id: int
    episode_id: int
    index: int
    flip: bool = False
    rotate_deg: float = 0.0


def _frames_index(engine: Engine, where) -> list[tuple[int, int, int, str]]:  # noqa: ANN001
    with engine.connect() as c:
        q = (
            select(Frame.id, Frame.episode_id, Frame.index, Frame.intervention)
            .join(Episode)
            .where(where)
        )
        return [tuple(r) for r in c.execute(q.order_by(Frame.id)).all()]


def d_init(engine: Engine) -> list[tuple[int, int, int, str]]:
    """(frame id, episode id, index, intervention) of expert, unsupervised frames."""
    return _frames_index(engine, (Episode.agent == "expert") & (Episode.supervisor.is_(None)))


def d_ia(engine: Engine) -> list[tuple[int, int, int, str]]:
    """Intervention frames."""
    return _frames_index(engine, Frame.intervention != "none")


def d_eh(
    engine: Engine, seed: int = 0, ratio: float = TARGET_RATIO, episodes: set[int] | None = None
) -> list[SampleRef]:
    """D_Init U D_IA, balanced to ``1 : ratio`` (intervention : non-intervention)."""
    rng = np.random.default_rng(seed)
    init = d_init(engine)
    ia = d_ia(engine)
    if episodes is not None:
        init = [r for r in init if r[1] in episodes]
        ia = [r for r in ia if r[1] in episodes]
    seen = {r[0] for r in ia}
    non = [SampleRef(r[0], r[1], r[2]) for r in init if r[0] not in seen and r[3] == "none"]
    iv = [SampleRef(r[0], r[1], r[2]) for r in ia]
    if not iv or not non:
        return non + iv
    want_iv = int(round(len(non) / ratio))
    out = list(non)
    if want_iv > len(iv):
        out += iv
        # Oversample interventions with augmentation: every repeat is flipped and/or rotated.
        for k in range(want_iv - len(iv)):
            base = iv[int(rng.integers(len(iv)))]
            flip = bool(k % 2 == 0) or bool(rng.random() < 0.5)
            rot = float(rng.uniform(-3.0, 3.0)) if (k % 2 == 1 or rng.random() < 0.5) else 0.0
            out.append(SampleRef(base.frame_id, base.episode_id, base.index, flip, rot))
    else:
        out += iv
        # Too many interventions for the ratio: oversample the non-intervention side.
        for _ in range(int(len(iv) * ratio) - len(non)):
            out.append(non[int(rng.integers(len(non)))])
    return out


def split_by_episode(
    refs: list[SampleRef], val_fraction: float = 0.15, seed: int = 0
) -> tuple[list[SampleRef], list[SampleRef]]:
    """Train/validation split by episode (a stable hash of the episode id), never by frame."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError("val_fraction must be in [0, 1)")

    def is_val(ep: int) -> bool:
        return (zlib.crc32(f"{seed}:{ep}".encode()) % 10_000) / 10_000 < val_fraction

    train = [r for r in refs if not is_val(r.episode_id)]
    val = [r for r in refs if is_val(r.episode_id)]
    return train, val


def mirror_views(
    left: np.ndarray, middle: np.ndarray, right: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mirrored scene's (left, middle, right) views."""
    return (
        np.ascontiguousarray(right[:, ::-1]),
        np.ascontiguousarray(middle[:, ::-1]),
        np.ascontiguousarray(left[:, ::-1]),
    )


def mirror_motion(m: np.ndarray) -> np.ndarray:
    out = np.array(m, dtype=np.float32, copy=True)
    out[..., list(LATERAL_MOTION)] *= -1.0
    return out


def mirror_action(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=np.float32, copy=True)
    out[..., 0] *= -1.0
    return out


def _rotate(img: np.ndarray, deg: float) -> np.ndarray:
    h, w = img.shape[:2]
    M = cv2.getRotationMatrix2D((w / 2, h / 2), deg, 1.0)
    return cv2.warpAffine(img, M, (w, h), borderMode=cv2.BORDER_REFLECT)


class FrameWindowDataset(Dataset):
    """Windows of ``window`` frames ending at each sample's frame (see module docstring).

    Each item is a dict of tensors:

    * ``images``: (window, 3, 3, H, W) float32 in [0, 1], views in (left, middle, right) order,
      channels RGB;
    * ``motion``: (window, 12) float32 motion states;
    * ``action``: (3,) the label: ``a_human`` on intervention frames, else the executed action;
    * ``a_base``: (3,); ``brake``: () 1.0 if the label's brake > 0.5; ``intervention``: () 0/1.
    """

    def __init__(self, url: str, refs: list[SampleRef], window: int = 4, chunk: int = 256) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self.url = url
        self.refs = refs
        self.window = window
        self.chunk = chunk
        self._pid: int | None = None
        self._engine: Engine | None = None
        self._cache: dict[tuple[int, int], dict] = {}

    def __len__(self) -> int:
        return len(self.refs)

    def _eng(self) -> Engine:
        # A fresh engine in every process: connections never cross a fork.
        if self._engine is None or self._pid != os.getpid():
            self._engine = make_engine(self.url)
            self._pid = os.getpid()
            self._cache = {}
        return self._engine

    def _load(self, episode_id: int, lo: int, hi: int) -> None:
        cols = (Frame.index, Frame.motion, Frame.a_base, Frame.a_human, Frame.a_exec, Frame.intervention,
                Frame.img_left, Frame.img_middle, Frame.img_right)  # fmt: skip
        with self._eng().connect() as c:
            rows = c.execute(
                select(*cols).where(
                    Frame.episode_id == episode_id, Frame.index >= lo, Frame.index <= hi
                )
            ).all()
        if len(self._cache) > 4 * self.chunk:
            self._cache.clear()
        for r in rows:
            self._cache[(episode_id, r[0])] = dict(
                zip(
                    (
                        "index",
                        "motion",
                        "a_base",
                        "a_human",
                        "a_exec",
                        "intervention",
                        "l",
                        "m",
                        "r",
                    ),
                    r,
                    strict=True,
                )
            )

    def _frame(self, episode_id: int, index: int) -> dict | None:
        key = (episode_id, index)
        if key not in self._cache:
            base = (index // self.chunk) * self.chunk
            self._load(episode_id, base - self.window, base + self.chunk)
        return self._cache.get(key)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        ref = self.refs[i]
        last = self._frame(ref.episode_id, ref.index)
        if last is None:
            raise IndexError(f"frame {ref.episode_id}/{ref.index} is not in the database")
        frames = []
        for k in range(ref.index - self.window + 1, ref.index + 1):
            f = self._frame(ref.episode_id, max(k, 0)) or last  # pad the start of an episode
            frames.append(f)
        views, motion = [], []
        for f in frames:
            if f["l"] is None:
                raise ValueError(
                    f"frame {ref.episode_id}/{f['index']} has no camera views (collected with --no-images)"
                )
            l_, m_, r_ = (decode_jpeg(f[k]) for k in ("l", "m", "r"))
            if ref.flip:
                l_, m_, r_ = mirror_views(l_, m_, r_)
            if ref.rotate_deg:
                l_, m_, r_ = (_rotate(v, ref.rotate_deg) for v in (l_, m_, r_))
            views.append(np.stack([v[..., ::-1] for v in (l_, m_, r_)]))  # BGR -> RGB
            mo = np.asarray(f["motion"], np.float32)
            motion.append(mirror_motion(mo) if ref.flip else mo)
        labelled = last["intervention"] != "none"
        action = np.asarray(last["a_human"] if labelled else last["a_exec"], np.float32)
        a_base = np.asarray(last["a_base"], np.float32)
        if ref.flip:
            action, a_base = mirror_action(action), mirror_action(a_base)
        imgs = (
            torch.from_numpy(np.ascontiguousarray(np.stack(views))).permute(0, 1, 4, 2, 3).float()
            / 255.0
        )
        return {
            "images": imgs,
            "motion": torch.from_numpy(np.stack(motion)),
            "action": torch.from_numpy(action),
            "a_base": torch.from_numpy(a_base),
            "brake": torch.tensor(1.0 if action[2] > 0.5 else 0.0),
            "intervention": torch.tensor(1.0 if labelled else 0.0),
        }
