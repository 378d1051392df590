"""Shared builders for storage tests."""

from __future__ import annotations

import numpy as np

from storage.frame import FrameRow
from storage.images import encode_jpeg

_JPEG = None


def jpeg() -> bytes:
    global _JPEG
    if _JPEG is None:
        rng = np.random.default_rng(0)
        _JPEG = encode_jpeg(rng.integers(0, 255, (144, 256, 3), dtype=np.uint8))
    return _JPEG


def row(episode_id: int, index: int, labelled: bool = False, images: bool = False) -> FrameRow:
    return FrameRow(
        episode_id=episode_id,
        index=index,
        time=index / 15.0,
        motion=tuple(float(i) for i in range(12)),
        a_base=(0.1, 0.5, 0.0),
        a_human=(-0.2, 0.0, 0.6) if labelled else None,
        a_exec=(-0.2, 0.0, 0.6) if labelled else (0.1, 0.5, 0.0),
        intervention="manual" if labelled else "none",
        t_value=0.3,
        img_left=jpeg() if images else None,
        img_middle=jpeg() if images else None,
        img_right=jpeg() if images else None,
    )
