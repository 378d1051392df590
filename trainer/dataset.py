"""The trainer's input pipeline: a streaming torch Dataset of frame windows over the database,
and its augmentation (flip and rotate, applied to both classes alike).

**Flip**: a horizontal flip mirrors the scene: the left and right views swap and each view is
mirrored, and every lateral quantity changes sign: steer in every action, and the motion state's
``lateral``, ``heading_error``, ``yaw_rate`` and ``steer`` (world ``x``/``y``/``heading`` are left
as they are; models use the route-relative ones). **Rotate**: all three views rotated by the same
small angle (+-3 degrees, camera roll); labels unchanged.

:class:`FrameWindowDataset` serves windows of ``window`` consecutive frames of one episode
(oldest first). It keeps only an index of ``(frame id, episode, index)`` in memory and fetches
the frames a batch needs from the database on demand, opening its own engine in each process,
so it is safe with DataLoader workers (no connection crosses a fork). Which frames it serves is
:mod:`storage.datasets` (D_Init, D_IA, D_Dep, D_EH), which imports no torch.
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import torch
from sqlalchemy import Engine, and_, or_, select
from torch.utils.data import Dataset

from sim.vocab import MOTION_FIELDS, N_TARGETS, VIEWS
from storage.datasets import SampleRef
from storage.engine import make_engine
from storage.models import Frame
from trainer.processor import ViewProcessor, brake_target

LATERAL_MOTION = tuple(
    MOTION_FIELDS.index(f) for f in ("lateral", "heading_error", "yaw_rate", "steer")
)
"""The motion fields a horizontal flip negates (world x / y / heading are left as they are)."""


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


def mirror_targets(t: np.ndarray) -> np.ndarray:
    """Route target points of the mirrored scene: every ``right`` coordinate changes sign."""
    out = np.array(t, dtype=np.float32, copy=True)
    out[..., 1::2] *= -1.0
    return out


def _rotate(img: np.ndarray, deg: float) -> np.ndarray:
    h, w = img.shape[:2]
    M = cv2.getRotationMatrix2D((w / 2, h / 2), deg, 1.0)
    return cv2.warpAffine(img, M, (w, h), borderMode=cv2.BORDER_REFLECT)


class FrameWindowDataset(Dataset):
    """Windows of ``window`` frames ending at each sample's frame (see module docstring).

    Each item is a dict of tensors:

    * ``images``: (window, 3, 3, H, W) **uint8**, views in (left, middle, right) order, channels
      RGB (the model scales to [0, 1]; uint8 keeps batches 4x smaller between processes);
      ``(H, W)`` is ``image_hw`` when given, else the stored size (144 x 256 by default);
    * ``motion``: (window, 12) float32 motion states;
    * ``action``: (3,) the label: ``a_human`` on intervention frames, else the executed action;
    * ``a_base``: (3,); ``brake``: () the brake target (``trainer.processor.brake_target``); ``intervention``: () 0/1;
    * ``act_mask``: () 1.0 when the label trains the action heads (0 for D_Dep, P_to only);
    * ``to_mask``: () 1.0 when the frame trains the takeover head (0 for D_Init);
    * ``targets``: (2 * N_TARGETS,) float32 route target points of the last frame [m] (zeros
      on frames recorded before targets were stored);
    * ``episode``: () int64, the episode id (validation reports DA per trajectory).

    Reads fetch exactly the frames a sample (or, through ``__getitems__``, a whole DataLoader
    batch) needs in one query, so random access costs one round trip per batch rather than a
    chunk per sample. The views are decoded by :class:`trainer.processor.ViewProcessor`, the
    serving policy's own processing (at half the stored size, libjpeg's half-scale decode).
    """

    _COLS = ("index", "motion", "a_base", "a_human", "a_exec", "intervention", "targets",
             *(f"img_{v}" for v in VIEWS))  # fmt: skip

    def __init__(
        self,
        url: str,
        refs: list[SampleRef],
        window: int = 4,
        image_hw: tuple[int, int] | None = None,
        cache_frames: int = 2048,
    ) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        if image_hw is not None and min(image_hw) < 1:
            raise ValueError("image_hw must be positive")
        self.url = url
        self.refs = refs
        self.window = window
        self.image_hw = None if image_hw is None else (int(image_hw[0]), int(image_hw[1]))
        self.cache_frames = cache_frames
        self._pid: int | None = None
        self._engine: Engine | None = None
        self._cache: dict[tuple[int, int], dict] = {}
        self.processor = ViewProcessor(self.image_hw)
        """The serving policy's own view processing (``trainer.processor``)."""

    def __len__(self) -> int:
        return len(self.refs)

    def _eng(self) -> Engine:
        # A fresh engine in every process: connections never cross a fork.
        if self._engine is None or self._pid != os.getpid():
            self._engine = make_engine(self.url)
            self._pid = os.getpid()
            self._cache = {}
        return self._engine

    def _window_keys(self, ref: SampleRef) -> list[tuple[int, int]]:
        return [
            (ref.episode_id, k) for k in range(max(ref.index - self.window + 1, 0), ref.index + 1)
        ]

    def _fetch(self, refs: list[SampleRef]) -> None:
        """Load every frame the windows of ``refs`` need that is not cached, in one query."""
        eng = self._eng()
        keys = {key for ref in refs for key in self._window_keys(ref)}
        if len(self._cache) + len(keys) > self.cache_frames:
            # Cheap bound on memory. Keep what this batch needs, drop the rest, *then* work
            # out what to fetch, so no frame of the batch is lost to the eviction.
            self._cache = {k: v for k, v in self._cache.items() if k in keys}
        want: dict[int, set[int]] = {}
        for e, ix in keys:
            if (e, ix) not in self._cache:
                want.setdefault(e, set()).add(ix)
        if not want:
            return
        cols = [Frame.episode_id, *(getattr(Frame, c) for c in self._COLS)]
        cond = or_(
            *(and_(Frame.episode_id == e, Frame.index.in_(sorted(ix))) for e, ix in want.items())
        )
        with eng.connect() as c:
            for r in c.execute(select(*cols).where(cond)).all():
                self._cache[(r[0], r[1])] = dict(zip(self._COLS, r[1:], strict=True))

    def _views(self, f: dict, ref: SampleRef) -> np.ndarray:
        if f["img_left"] is None:
            raise ValueError(
                f"frame {ref.episode_id}/{f['index']} has no camera views (collected with --no-images)"
            )
        l_, m_, r_ = (self.processor.decode(f[f"img_{v}"]) for v in VIEWS)
        if ref.flip:
            l_, m_, r_ = mirror_views(l_, m_, r_)
        if ref.rotate_deg:
            l_, m_, r_ = (_rotate(v, ref.rotate_deg) for v in (l_, m_, r_))
        return self.processor.to_model((l_, m_, r_))

    def _item(self, ref: SampleRef) -> dict[str, torch.Tensor]:
        last = self._cache.get((ref.episode_id, ref.index))
        if last is None:
            raise IndexError(f"frame {ref.episode_id}/{ref.index} is not in the database")
        # Pad the start of an episode by repeating its first frame; a frame missing from the
        # database (a gap) is filled with the nearest earlier one that exists.
        got = [self._cache.get(k) for k in self._window_keys(ref)]
        first = next(f for f in got if f is not None)
        frames = []
        for f in got:
            frames.append(f if f is not None else (frames[-1] if frames else first))
        frames = [frames[0]] * (self.window - len(frames)) + frames
        views = np.stack([self._views(f, ref) for f in frames])  # (T, 3, H, W, 3)
        motion = np.stack([np.asarray(f["motion"], np.float32) for f in frames])
        if ref.flip:
            motion = mirror_motion(motion)
        live = last["intervention"] != "none"
        labelled = live or ref.relabelled or ref.lead_up
        if live:
            label = last["a_human"]
        elif ref.relabel is not None:
            label = ref.relabel
        else:
            label = last["a_base"] if ref.label_base else last["a_exec"]
        action = np.asarray(label, np.float32)
        a_base = np.asarray(last["a_base"], np.float32)
        targets = (
            np.zeros(2 * N_TARGETS, np.float32)
            if last["targets"] is None
            else np.asarray(last["targets"], np.float32)
        )
        if ref.flip:
            action, a_base = mirror_action(action), mirror_action(a_base)
            targets = mirror_targets(targets)
        return {
            "images": torch.from_numpy(np.ascontiguousarray(views.transpose(0, 1, 4, 2, 3))),
            "motion": torch.from_numpy(motion),
            "action": torch.from_numpy(action),
            "a_base": torch.from_numpy(a_base),
            "brake": torch.tensor(brake_target(action)),
            "intervention": torch.tensor(1.0 if labelled else 0.0),
            "act_mask": torch.tensor(1.0 if ref.act_label else 0.0),
            "to_mask": torch.tensor(1.0 if ref.to_label else 0.0),
            "targets": torch.from_numpy(targets),
            "episode": torch.tensor(ref.episode_id, dtype=torch.int64),
        }

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        ref = self.refs[i]
        self._fetch([ref])
        return self._item(ref)

    def __getitems__(self, indices: list[int]) -> list[dict[str, torch.Tensor]]:
        """A whole batch with one database query (DataLoader and Subset call this)."""
        refs = [self.refs[i] for i in indices]
        self._fetch(refs)
        return [self._item(r) for r in refs]
