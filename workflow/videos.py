"""A recorded episode as a video (``hilobc replay --video``, ``GET
/api/episodes/{id}/video.mp4``, the dashboard's Replay tab): its stored frames through
:mod:`sim.video`.

What a recording holds is what the video shows: the three stored views (JPEG), the HUD numbers
of each frame, and who drove it. The bird's-eye view is drawn from the route's map with the ego
at its recorded pose and the lights at the frame's time (their cycle is a function of time);
other traffic is not recorded, so it is not drawn. Who drove: the supervisor on intervention
frames; otherwise MOBC's share of the executed action, ``(a_exec - a_base) . (a_mobc - a_base) /
|a_mobc - a_base|^2``, above one half (the fusion's authority, recovered from the actions).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
from sqlalchemy import Engine, func, select

from sim.hil.trigger import DEFAULT_THRESHOLD
from sim.video import VIEW_H, VIEW_W, VideoFrame, VideoWriter, driver_of
from sim.vocab import VIEWS
from storage.engine import read_session
from storage.images import decode_jpeg
from storage.models import Episode, Frame

CHUNK = 300
"""Frames read from the database at a time."""


class VideoError(ValueError):
    """The episode cannot be rendered (the reason is for the user)."""


def _authority(a_exec, a_base, a_mobc) -> float | None:
    if a_mobc is None or a_base is None:
        return None
    e, b, m = (np.asarray(x[:3], float) for x in (a_exec, a_base, a_mobc))
    d = m - b
    n = float(d @ d)
    if n < 1e-8:  # MOBC proposed what the base did: the frame is the base's
        return 0.0
    return float(np.clip((e - b) @ d / n, 0.0, 1.0))


def _blank(text: str) -> np.ndarray:
    import cv2

    img = np.full((VIEW_H, VIEW_W, 3), 48, np.uint8)
    cv2.putText(img, text, (12, VIEW_H // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (200, 200, 200), 1,
                cv2.LINE_AA)  # fmt: skip
    return img


def episode_video(
    engine: Engine,
    episode_id: int,
    path: str | Path,
    threshold: float = DEFAULT_THRESHOLD,
    stop: threading.Event | None = None,
) -> int:
    """Render episode ``episode_id`` into the MP4 at ``path``; the number of frames."""
    from sim.road.routes import get_route
    from sim.vocab import MOTION_FIELDS
    from sim.world.core import World

    with read_session(engine) as c:
        ep = c.get(Episode, episode_id)
        if ep is None:
            raise VideoError(f"no episode {episode_id}")
        route, seed, infr = ep.route, ep.seed, list(ep.infractions or [])
        n = c.execute(select(func.count()).select_from(Frame)
                      .where(Frame.episode_id == episode_id)).scalar_one()  # fmt: skip
    if n == 0:
        raise VideoError(f"episode {episode_id} has no recorded frames")
    try:
        world = World(get_route(route), seed=seed)  # the route's map and lights, for the BEV
    except KeyError as e:
        raise VideoError(f"episode {episode_id}'s route {route!r} is unknown here: {e}") from None
    events = sorted((int(i.get("frame", 0)), float(i.get("time", 0.0)), str(i.get("type")))
                    for i in infr)  # fmt: skip
    cols = (Frame.index, Frame.time, Frame.motion, Frame.intervention, Frame.instruction,
            Frame.t_value, Frame.p_to, Frame.a_exec, Frame.a_base, Frame.a_mobc,
            *(getattr(Frame, f"img_{v}") for v in VIEWS))  # fmt: skip
    idx = {k: i for i, k in enumerate(MOTION_FIELDS)}
    blank = (_blank("no views recorded"),) * 3
    written = 0
    with VideoWriter(path) as vw:
        last = -1
        while True:
            if stop is not None and stop.is_set():
                raise VideoError("stopped")
            with read_session(engine) as c:
                rows = c.execute(select(*cols).where(Frame.episode_id == episode_id,
                                                     Frame.index > last)
                                 .order_by(Frame.index).limit(CHUNK)).all()  # fmt: skip
            if not rows:
                break
            for r in rows:
                last = int(r[0])
                m = r[2]
                x, y, h = (float(m[idx[k]]) for k in ("x", "y", "heading"))
                imgs = r[10:]
                views = (tuple(decode_jpeg(bytes(v)) for v in imgs)
                         if all(v is not None for v in imgs) else blank)  # fmt: skip
                t = float(r[1])
                so_far = tuple((et, ek) for ef, et, ek in events if ef <= last)
                vw.write(VideoFrame(
                    views=views,  # type: ignore[arg-type]
                    birdseye=world.render_birdseye(pose=(x, y, h), at_time=t), time=t,
                    speed=float(m[idx["speed"]]), instruction=r[4] or "",
                    driver=driver_of(r[3], _authority(r[7], r[8], r[9]), None),
                    intervention=r[3], t_value=r[5], threshold=threshold, p_to=r[6],
                    infractions=so_far,
                ))  # fmt: skip
                written += 1
    return written


class VideoJobs:
    """One episode video at a time for the API (a small locked object): rendering takes the
    CPU for seconds to a minute, so a second request while one renders gets a 409."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self._lock = threading.Lock()

    def render(self, engine: Engine, episode_id: int) -> Path:
        """The episode's MP4 (rendered now; raises :class:`VideoBusy` while another renders)."""
        if not self._lock.acquire(blocking=False):
            raise VideoBusy("another episode video is being rendered; try again shortly")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            path = self.out_dir / f"episode-{episode_id}.mp4"
            tmp = path.with_suffix(".part.mp4")
            episode_video(engine, episode_id, tmp)
            tmp.replace(path)
            return path
        finally:
            self._lock.release()


class VideoBusy(RuntimeError):
    """An episode video is already being rendered."""
