"""Camera views <-> JPEG bytes (OpenCV): the codec only; what MOBC makes of a view is
``trainer.processor``. Quality is configurable; at 256x144 and quality 85 a
view is about 6-9 kB, so a frame's three views are about 20-27 kB (bench/storage_speed.py)."""

from __future__ import annotations

import cv2
import numpy as np

DEFAULT_QUALITY = 85


def encode_jpeg(img: np.ndarray, quality: int = DEFAULT_QUALITY) -> bytes:
    """Encode a (H, W, 3) uint8 BGR image."""
    if not (1 <= quality <= 100):
        raise ValueError("JPEG quality must be in [1, 100]")
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {img.dtype} {img.shape}")
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4}


def decode_jpeg(data: bytes, reduce: int = 1) -> np.ndarray:
    """Decode JPEG bytes to (H, W, 3) uint8 BGR; ``reduce`` 2 or 4 decodes at 1/2 or 1/4 size
    (libjpeg DCT scaling, faster than a full decode)."""
    if reduce not in _REDUCED:
        raise ValueError("reduce must be 1, 2 or 4")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED[reduce])
    if img is None:
        raise ValueError("not a decodable JPEG")
    return img
