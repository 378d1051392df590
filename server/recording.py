"""Recording episodes into the database: sim frame records -> storage rows.

This is where ``sim`` and ``storage`` meet (neither imports the other).
"""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import Engine

from sim.episode import FrameRecord, run_episode
from storage.engine import write_transaction
from storage.images import DEFAULT_QUALITY, encode_jpeg
from storage.models import Episode
from storage.writer import FrameRow, FrameWriter


def frame_row(
    rec: FrameRecord,
    episode_id: int,
    quality: int = DEFAULT_QUALITY,
    model_version_id: int | None = None,
) -> FrameRow:
    """The storage row of one frame (JPEG-encoding the camera views when present)."""
    cams = rec.observation.cameras
    imgs = (
        [encode_jpeg(v, quality) for v in cams.views()] if cams is not None else [None, None, None]
    )
    t = rec.trigger
    return FrameRow(
        episode_id=episode_id,
        index=rec.frame,
        time=rec.time,
        motion=tuple(float(x) for x in rec.observation.motion.as_vector()),
        a_base=tuple(rec.a_base.as_array().tolist()),
        a_human=tuple(rec.a_human.as_array().tolist()) if rec.a_human is not None else None,
        a_exec=tuple(rec.a_exec.as_array().tolist()),
        intervention=rec.intervention,
        prompt=rec.prompt,
        instruction=rec.instruction,
        t_value=float(t.T),
        t_obstacle=float(t.obstacle),
        t_path=float(t.path),
        t_state=float(t.state),
        p_to=rec.p_to,
        uncertainty=rec.uncertainty,
        model_version_id=model_version_id,
        img_left=imgs[0],
        img_middle=imgs[1],
        img_right=imgs[2],
    )


def record_route(
    engine: Engine,
    route: str,
    agent: str,
    supervisor: str | None = None,
    seed: int = 0,
    quality: int = DEFAULT_QUALITY,
    cameras: bool = True,
    mode: str = "headless",
    noise: float = 0.0,
) -> dict:
    """Drive one route headless and record every frame; returns the episode's result JSON.

    ``noise`` > 0 injects steer perturbations of that peak (:mod:`sim.noise`); such an episode
    is recorded with mode ``'dart'`` and its frames are labelled with the agent's own action."""
    from sim.noise import SteerNoise
    from sim.supervisors import make_supervisor

    steer_noise = SteerNoise(amplitude=noise, seed=seed) if noise > 0 else None
    if steer_noise is not None:
        mode = "dart"
    sup = make_supervisor(supervisor, None, seed) if supervisor else None

    def add(s):  # noqa: ANN001, ANN202
        e = Episode(
            route=route,
            agent=agent,
            supervisor=f"sim:{supervisor}" if supervisor else None,
            mode=mode,
            seed=seed,
        )
        s.add(e)
        s.flush()
        return e.id

    ep_id = write_transaction(engine, add)
    writer = FrameWriter(engine)
    gen = run_episode(route, agent, supervisor=sup, seed=seed, cameras=cameras, noise=steer_noise)
    while True:
        try:
            rec = next(gen)
        except StopIteration as stop:
            result = stop.value
            break
        writer.submit(frame_row(rec, ep_id, quality))
    if not writer.close(timeout=120):
        raise RuntimeError(
            f"frame writer could not commit episode {ep_id}: {writer.stats.last_error}"
        )

    def finish(s):  # noqa: ANN001, ANN202
        e = s.get(Episode, ep_id)
        e.ended_at = datetime.now(UTC)
        e.ds, e.rc, e.is_, e.failure = result.ds, result.rc, result.is_, result.failure
        e.infractions = result.infractions

    write_transaction(engine, finish)
    out = result.to_json()
    out["episode_id"] = ep_id
    out["frames_written"] = writer.stats.written
    return out


def _collect_one(args: tuple) -> dict:
    url, route, agent, supervisor, seed, quality, cameras, noise = args
    from storage.engine import make_engine

    engine = make_engine(url)
    try:
        return record_route(engine, route, agent, supervisor, seed, quality, cameras, noise=noise)
    finally:
        engine.dispose()
