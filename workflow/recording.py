"""Recording episodes into the database: sim frame records -> storage rows.

This is where the simulator and storage meet (storage takes only ``sim.vocab`` from ``sim``). An episode is
``running`` while recorded and ends ``finished`` (scored), ``aborted`` (stopped: a signal, the
stop flag, or found orphaned at the next start) or ``failed`` (an error); the frames committed
before an abort are kept.
"""

from __future__ import annotations

import sys
import threading
from datetime import UTC, datetime
from typing import TYPE_CHECKING

from sqlalchemy import Engine

from sim.jobs import JobError, JobStopped, shared_counter, stop_requested
from storage.engine import write_transaction
from storage.frame import FrameRow
from storage.images import DEFAULT_QUALITY, encode_jpeg
from storage.lifecycle import owner_token
from storage.models import Episode
from storage.writer import FrameWriter

BUDGET_COUNTER = "intervention_budget"
"""Name of the shared counter of a collection-wide intervention budget (sim/jobs.py)."""

if TYPE_CHECKING:  # the simulator is imported where episodes run, not by every recorder user
    from sim.hil.episode import EpisodeResult, FrameRecord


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
        targets=rec.observation.plan.targets or None,
        a_mobc=tuple(rec.a_mobc.as_array().tolist()) if rec.a_mobc is not None else None,
        img_left=imgs[0],
        img_middle=imgs[1],
        img_right=imgs[2],
    )


class EpisodeRecorder:
    """One episode's rows: :meth:`begin` inserts the episode (``running``, owned by this
    process), :meth:`submit` hands frame rows to a :class:`FrameWriter` (never blocks),
    :meth:`finish` flushes and stores the score (``finished``), :meth:`abort` flushes what was
    submitted and marks the episode ``aborted`` or ``failed`` (no score: it is not a drive)."""

    def __init__(self, engine: Engine, flush_timeout: float = 120.0) -> None:
        self.engine = engine
        self.flush_timeout = flush_timeout
        self.episode_id: int | None = None
        self.writer: FrameWriter | None = None

    def begin(self, **episode: object) -> int:
        owner = owner_token()

        def add(s):
            e = Episode(status="running", owner=owner, **episode)
            s.add(e)
            s.flush()
            return e.id

        self.episode_id = write_transaction(self.engine, add)
        self.writer = FrameWriter(self.engine)
        return self.episode_id

    def submit(self, row: FrameRow) -> bool:
        assert self.writer is not None, "begin() first"
        return self.writer.submit(row)

    @property
    def written(self) -> int:
        return self.writer.stats.written if self.writer is not None else 0

    def _close_writer(self, timeout: float) -> None:
        if self.writer is not None and not self.writer.close(timeout=timeout):
            raise RuntimeError(
                f"frame writer could not commit episode {self.episode_id}: "
                f"{self.writer.stats.last_error}"
            )

    def finish(self, result: EpisodeResult) -> None:
        self._close_writer(self.flush_timeout)

        def done(s):
            e = s.get(Episode, self.episode_id)
            e.status, e.ended_at = "finished", datetime.now(UTC)
            e.ds, e.rc, e.is_, e.failure = result.ds, result.rc, result.is_, result.failure
            e.infractions = result.infractions

        write_transaction(self.engine, done)

    def abort(self, status: str = "aborted", reason: str | None = None) -> None:
        """Flush the submitted frames (they are valid corrective pairs) and mark the episode."""
        if self.episode_id is None:
            return
        try:
            self._close_writer(min(self.flush_timeout, 10.0))
        finally:

            def mark(s):
                e = s.get(Episode, self.episode_id)
                e.status, e.ended_at, e.failure = status, datetime.now(UTC), reason

            write_transaction(self.engine, mark)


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
    stop: threading.Event | None = None,
    agent_kwargs: dict | None = None,
    policy: tuple[str, dict] | None = None,
    budget: int | None = None,
    pool=None,  # (sim.hil.supervisors.FramePool)
) -> dict:
    """Drive one route headless and record every frame; returns the episode's result JSON
    (``status`` 'finished', or 'aborted' when ``stop`` was set before the route ended).

    ``noise`` > 0 injects steer perturbations of that peak (:mod:`sim.hil.noise`); such an episode
    is recorded with mode ``'dart'`` and its frames are labelled with the agent's own action.
    ``policy`` = (name, kwargs) of the ``hilobc.policies`` entry points (``sim.agents.base.make_policy``) drives beside the agent through
    eq. 4 (the deployment phase); its ``version`` kwarg is stored on the episode and on every
    frame, with the frame's P_to.
    ``budget`` caps the supervisor's intervention frames of this episode; ``pool`` is a cap
    shared with other episodes (``collect --budget``), and ``budget`` is then its size, stored
    on the episode either way.
    An exception (or a signal's :class:`sim.jobs.JobStopped`) marks the episode aborted or
    failed, after its submitted frames are committed, and propagates."""
    from sim.agents import make_agent
    from sim.agents.base import make_policy
    from sim.hil.episode import EpisodeSession
    from sim.hil.noise import SteerNoise
    from sim.hil.supervisors import make_supervisor

    driver = make_agent(agent, seed=seed, **(agent_kwargs or {}))
    pol = make_policy(policy[0], **policy[1]) if policy else None
    version = (policy[1].get("version") if policy else None) or (agent_kwargs or {}).get("version")
    steer_noise = SteerNoise(amplitude=noise, seed=seed) if noise > 0 else None
    if steer_noise is not None:
        mode = "dart"
    sup = (
        make_supervisor(supervisor, None if pool is not None else budget, seed, pool)
        if supervisor
        else None
    )
    rec = EpisodeRecorder(engine)
    ep_id = rec.begin(
        route=route,
        agent=agent,
        supervisor=f"sim:{supervisor}" if supervisor else None,
        mode=mode,
        seed=seed,
        model_version_id=version,
        budget=budget if supervisor else None,
    )
    session = EpisodeSession(
        route, driver, supervisor=sup, policy=pol, seed=seed, cameras=cameras, noise=steer_noise
    )
    try:
        while (fr := session.step()) is not None:
            rec.submit(frame_row(fr, ep_id, quality, version))
            if stop is not None and stop.is_set():
                rec.abort("aborted", "stopped")
                out = session.result().to_json()  # as it stood; not a scored drive
                out.update(status="aborted", episode_id=ep_id, frames_written=rec.written)
                return out
        result = session.result()
    except (KeyboardInterrupt, JobStopped, SystemExit):
        rec.abort("aborted", "stopped")
        raise
    except BaseException as e:
        rec.abort("failed", type(e).__name__[:32])
        raise
    rec.finish(result)
    out = result.to_json()
    out.update(status="finished", episode_id=ep_id, frames_written=rec.written)
    return out


def collect_one(args: tuple) -> dict | None:
    """A pool job of ``hilobc collect``: record one route (worker side; see sim/jobs.py).
    Database errors become one clear line (:class:`sim.jobs.JobError`)."""
    url, route, agent, agent_kwargs, policy, supervisor, seed, quality, cameras, noise, budget = (
        args
    )
    from sqlalchemy.exc import SQLAlchemyError

    from storage.engine import DatabaseError, explain_db_error, make_engine

    try:
        engine = make_engine(url)
    except DatabaseError as e:
        raise JobError(str(e)) from None
    try:
        return record_route(
            engine, route, agent, supervisor, seed, quality, cameras, noise=noise,
            stop=stop_requested(), agent_kwargs=agent_kwargs, policy=policy,
            budget=budget, pool=shared_counter(BUDGET_COUNTER) if budget is not None else None,
        )  # fmt: skip
    except SQLAlchemyError as e:
        raise JobError(explain_db_error(e, url)) from None
    finally:
        engine.dispose()


def collect_routes(
    url: str,
    ids: list[str],
    agent: str,
    agent_kwargs: dict,
    policy: tuple[str, dict] | None,
    supervisor: str | None,
    seed: int,
    workers: int,
    quality: int = 85,
    cameras: bool = True,
    noise: float = 0.0,
    desc: str = "collect",
    budget: int | None = None,
    backend: str = "local",
) -> list[dict]:
    """Record one episode per route into ``url`` with a pool of workers (sim/jobs.py: a signal
    stops them, in-progress episodes are marked aborted); the per-episode results.

    ``budget`` caps the supervisor's intervention frames over the *whole collection*: one
    counter shared by every worker (``sim.jobs.SharedCounter``), recorded on each episode."""
    from tqdm import tqdm

    from sim.jobs import SharedCounter, run_pool

    if budget is not None and budget < 0:
        raise ValueError("budget must be >= 0")
    counters = {BUDGET_COUNTER: SharedCounter(budget)} if budget is not None else {}
    jobs = [
        (url, rid, agent, agent_kwargs, policy, supervisor, seed, quality, cameras, noise, budget)
        for rid in ids
    ]
    frames = 0
    with tqdm(total=len(jobs), desc=desc, unit="route", file=sys.stderr) as bar:

        def on_result(r: dict) -> None:
            nonlocal frames
            frames += r["frames_written"]
            bar.update(1)
            bar.set_postfix(frames=frames)

        return run_pool(
            collect_one, jobs, workers, on_result=on_result, label=lambda j: j[1],
            counters=counters, backend=backend,
        )  # fmt: skip
