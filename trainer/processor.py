"""MOBC's processor: the one place where camera views become model input, labels become
training targets and model outputs become an action. The training dataset
(``trainer.dataset``) and the driving policy (``trainer.policy``) both call it, unchanged.

**No train/serve skew.** Training reads the views as stored: JPEG (quality 85 by default),
decoded at half scale by libjpeg when that gives the model's ``image_hw`` (its DCT scaling:
cheap and a proper low-pass), else decoded in full and area-resized. Serving gets the raw
render, so :meth:`ViewProcessor.from_render` first encodes it exactly as the recorder stores it
and then takes the same decode. The model therefore sees bit for bit the same input for the
same render in training and in serving; the round trip costs about 1 ms a frame for three
256 x 144 views (``bench/processor_skew.py`` measures both the cost and what the skew was).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from sim.vocab import BRAKE_ON
from storage.images import DEFAULT_QUALITY, decode_jpeg, encode_jpeg


class ViewProcessor:
    """Camera views -> ``(n, h, w, 3)`` uint8 **RGB** model input at ``hw`` (None: as stored).

    Views in and between steps are OpenCV's BGR, so augmentation (``trainer.dataset``'s flip and
    rotation) runs on the decoded views before :meth:`to_model`."""

    def __init__(self, hw: tuple[int, int] | None, quality: int = DEFAULT_QUALITY) -> None:
        if hw is not None and (len(hw) != 2 or min(hw) < 1):
            raise ValueError(f"hw must be a positive (height, width), got {hw!r}")
        if not 1 <= quality <= 100:
            raise ValueError("JPEG quality must be in [1, 100]")
        self.hw = None if hw is None else (int(hw[0]), int(hw[1]))
        self.quality = int(quality)
        """The JPEG quality a render is encoded at before serving: the recording's (85 unless
        ``--quality`` / ``HILOBC_JPEG_QUALITY`` changed it)."""
        self._half_scale: bool | None = None
        """Whether a half-scale decode gives ``hw`` (learnt on the first view: the views of one
        source share a size, so no view is decoded twice once this is known)."""

    def decode(self, jpeg: bytes) -> np.ndarray:
        """One stored view (JPEG bytes) -> (h, w, 3) uint8 BGR at ``hw``."""
        if self.hw is None:
            return decode_jpeg(jpeg)
        if self._half_scale is not False:
            img = decode_jpeg(jpeg, reduce=2)
            self._half_scale = img.shape[:2] == self.hw
            if self._half_scale:
                return img
        img = decode_jpeg(jpeg)
        if img.shape[:2] == self.hw:
            return img
        return cv2.resize(img, (self.hw[1], self.hw[0]), interpolation=cv2.INTER_AREA)

    @staticmethod
    def to_model(views: Sequence[np.ndarray]) -> np.ndarray:
        """Decoded (h, w, 3) BGR views -> one (n, h, w, 3) uint8 RGB array."""
        return np.ascontiguousarray(np.stack(views)[..., ::-1])

    def from_stored(self, jpegs: Sequence[bytes]) -> np.ndarray:
        """Stored views, in ``sim.vocab.VIEWS`` order -> model input."""
        return self.to_model([self.decode(j) for j in jpegs])

    def from_render(self, views: Sequence[np.ndarray]) -> np.ndarray:
        """Rendered (H, W, 3) uint8 BGR views -> model input, through the stored encoding."""
        return self.from_stored([encode_jpeg(v, self.quality) for v in views])


def brake_target(action: np.ndarray | Sequence[float]) -> float:
    """The brake head's training target for a label ``[steer, throttle, brake]``: 1.0 when it
    brakes (more than ``sim.vocab.BRAKE_ON``), else 0.0."""
    return 1.0 if float(action[2]) > BRAKE_ON else 0.0


def to_action(steer: float, throttle: float, brake: float, brake_p: float) -> tuple[float, ...]:
    """The model's heads -> ``(steer, throttle, brake)``: when the brake decision fires
    (``brake_p`` > 0.5) the regressed brake applies, at least the label threshold, and no
    throttle; otherwise the throttle applies and no brake. The caller clips to the ranges."""
    if brake_p > 0.5:
        return (steer, 0.0, max(brake, BRAKE_ON))
    return (steer, throttle, 0.0)
