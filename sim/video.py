"""Videos of drives (issue "open"): each frame is the three camera views above the bird's-eye
view and a HUD, written as H.264 MP4 that browsers play.

* **Layout** (768 x 544 px): the views left / middle / right across the top (3 x 256 x 144);
  below, the bird's-eye view (400 x 400) and the HUD panel (368 x 400).
* **HUD**: a band coloured by who drives (:data:`DRIVER_COLOURS`: grey for the base agent,
  blue while MOBC holds control through the fusion, orange for the supervisor, with its
  intervention kind); the instruction; the speed; T against its threshold and P_to as bars;
  and each infraction, in red, for :data:`INFRACTION_HOLD_S` after it happened.
* **Encoding**: imageio-ffmpeg (its wheel ships an ffmpeg binary), libx264, yuv420p and
  ``+faststart``, 15 fps: the profile every browser plays (OpenCV's ``mp4v`` does not).

:func:`compose` draws one :class:`VideoFrame`; :class:`VideoWriter` encodes a sequence. The
callers turn a live episode (``hilobc drive --video``) or a recorded one (``hilobc replay``)
into :class:`VideoFrame` records.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

FPS = 15
WIDTH, HEIGHT = 768, 544
VIEW_H, VIEW_W = 144, 256
BEV = 400
DRIVER_COLOURS = {
    "base": (128, 128, 128),
    "mobc": (230, 120, 20),
    "supervisor": (0, 140, 255),
}
"""The HUD band's colour (BGR) by who drives the frame."""
INFRACTION_HOLD_S = 3.0
"""How long an infraction stays on the HUD [s]."""


@dataclass(frozen=True)
class VideoFrame:
    """What one video frame shows."""

    views: tuple[np.ndarray, np.ndarray, np.ndarray]
    """Left, middle, right camera views, (144, 256, 3) uint8 BGR each."""
    birdseye: np.ndarray
    """(400, 400, 3) uint8 BGR."""
    time: float
    """Simulation time [s]."""
    speed: float
    """Ego speed [m/s]."""
    instruction: str
    driver: str
    """``base`` | ``mobc`` | ``supervisor`` (:data:`DRIVER_COLOURS`)."""
    intervention: str = "none"
    """The supervisor's intervention kind (``manual`` | ``prompt``) or ``none``."""
    t_value: float | None = None
    """The takeover trigger T (None: not computed)."""
    threshold: float = 0.6
    """T's threshold."""
    p_to: float | None = None
    """MOBC's takeover probability (None: no MOBC)."""
    infractions: tuple[tuple[float, str], ...] = field(default_factory=tuple)
    """(time [s], type) of the infractions so far; the recent ones are shown."""


def _bar(img: np.ndarray, x: int, y: int, w: int, frac: float, colour: tuple, mark: float | None
         = None) -> None:  # fmt: skip
    cv2.rectangle(img, (x, y), (x + w, y + 14), (70, 70, 70), -1)
    cv2.rectangle(img, (x, y), (x + int(w * min(max(frac, 0.0), 1.0)), y + 14), colour, -1)
    if mark is not None:
        mx = x + int(w * min(max(mark, 0.0), 1.0))
        cv2.line(img, (mx, y - 3), (mx, y + 17), (255, 255, 255), 2)


def _text(img: np.ndarray, s: str, x: int, y: int, scale: float = 0.5, colour: tuple =
          (235, 235, 235), thick: int = 1) -> None:  # fmt: skip
    cv2.putText(img, s, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def compose(f: VideoFrame) -> np.ndarray:
    """One (544, 768, 3) uint8 BGR frame."""
    img = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    for i, v in enumerate(f.views):
        if v.shape[:2] != (VIEW_H, VIEW_W):
            v = cv2.resize(v, (VIEW_W, VIEW_H), interpolation=cv2.INTER_AREA)
        img[:VIEW_H, i * VIEW_W : (i + 1) * VIEW_W] = v
    bev = f.birdseye
    if bev.shape[:2] != (BEV, BEV):
        bev = cv2.resize(bev, (BEV, BEV), interpolation=cv2.INTER_AREA)
    img[VIEW_H:, :BEV] = bev
    x0, y0, w = BEV + 12, VIEW_H, WIDTH - BEV - 24
    img[y0:, BEV:] = (32, 32, 32)
    colour = DRIVER_COLOURS[f.driver]
    img[y0 : y0 + 40, BEV:] = colour
    who = {"base": "BASE AGENT", "mobc": "MOBC (gated)",
           "supervisor": f"SUPERVISOR ({f.intervention})"}[f.driver]  # fmt: skip
    _text(img, who, x0, y0 + 27, 0.7, (255, 255, 255), 2)
    y = y0 + 66
    for line in textwrap.wrap(f.instruction or "-", 30)[:2]:
        _text(img, line, x0, y, 0.6, (255, 255, 255), 2)
        y += 24
    y += 8
    _text(img, f"{f.speed * 3.6:5.1f} km/h", x0, y, 0.7, (255, 255, 255), 2)
    _text(img, f"t {f.time:6.1f} s", x0 + 190, y, 0.5)
    y += 30
    if f.t_value is not None:
        hi = f.t_value >= f.threshold
        _text(img, f"T {f.t_value:4.2f} / {f.threshold:.2f}", x0, y)
        scale = 2.0 * f.threshold  # the threshold sits mid-bar
        _bar(img, x0 + 130, y - 12, w - 130, f.t_value / scale, (0, 0, 230) if hi else
             (0, 190, 0), mark=0.5)  # fmt: skip
        y += 28
    if f.p_to is not None:
        _text(img, f"P_to {f.p_to:4.2f}", x0, y)
        _bar(img, x0 + 130, y - 12, w - 130, f.p_to, DRIVER_COLOURS["mobc"], mark=0.5)
        y += 28
    recent = [(t, k) for t, k in f.infractions if 0.0 <= f.time - t <= INFRACTION_HOLD_S]
    y += 6
    for t, k in recent[-4:]:
        _text(img, f"! {k.replace('_', ' ')}  ({t:.1f} s)", x0, y, 0.55, (60, 60, 255), 2)
        y += 24
    return img


class VideoWriter:
    """H.264 MP4 at :data:`FPS` (a context manager): ``write(frame)`` per :class:`VideoFrame`
    or composed image."""

    def __init__(self, path: str | Path, fps: int = FPS) -> None:
        import imageio_ffmpeg

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.frames = 0
        self._gen = imageio_ffmpeg.write_frames(
            str(self.path), (WIDTH, HEIGHT), fps=fps, codec="libx264", pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p", quality=None, bitrate=None, macro_block_size=16,
            output_params=["-crf", "23", "-preset", "veryfast", "-movflags", "+faststart"],
            ffmpeg_log_level="error",
        )  # fmt: skip
        self._gen.send(None)

    def write(self, frame: VideoFrame | np.ndarray) -> None:
        img = compose(frame) if isinstance(frame, VideoFrame) else frame
        self._gen.send(np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
        self.frames += 1

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()
            self._gen = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def driver_of(intervention: str, authority: float | None, p_to: float | None) -> str:
    """Who drove a frame: the supervisor when it intervened, MOBC when the fusion gave it
    control (authority > 0.5, or P_to > 0.5 when the authority was not recorded), else the
    base agent."""
    if intervention and intervention != "none":
        return "supervisor"
    a = authority if authority is not None else p_to
    return "mobc" if a is not None and a > 0.5 else "base"


class DriveRecorder:
    """A live episode to video: pass :meth:`observe` as ``run_route``'s ``observer`` (it sees
    the world before each step: the bird's-eye view and the infractions so far) and
    :meth:`on_frame` as its ``on_frame`` (run the route with ``cameras=True``)."""

    def __init__(self, path: str | Path, threshold: float = 0.6) -> None:
        self.writer = VideoWriter(path)
        self.threshold = threshold
        self._bev: np.ndarray | None = None
        self._infractions: tuple[tuple[float, str], ...] = ()

    def observe(self, world) -> None:  # (sim.world.core.World)
        self._bev = world.render_birdseye()
        self._infractions = tuple((i.time, i.type) for i in world.score.infractions)

    def on_frame(self, rec) -> None:  # (sim.hil.episode.FrameRecord)
        cams = rec.observation.cameras
        if cams is None or self._bev is None:
            raise ValueError("a video needs the camera views: run the route with cameras=True")
        self.writer.write(VideoFrame(
            views=cams.views(), birdseye=self._bev, time=rec.time,
            speed=rec.observation.motion.speed, instruction=rec.instruction,
            driver=driver_of(rec.intervention, rec.authority, rec.p_to),
            intervention=rec.intervention, t_value=rec.trigger.T, threshold=self.threshold,
            p_to=rec.p_to, infractions=self._infractions,
        ))  # fmt: skip

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> DriveRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
