"""The trainer worker: claims queued training rounds from the database and runs them, away from
the live loop.

* **Claiming** (:func:`claim_next`): the oldest ``queued`` round becomes ``running`` and owned by
  this process in one write transaction (``BEGIN IMMEDIATE`` on SQLite, ``SELECT ... FOR UPDATE
  SKIP LOCKED`` on PostgreSQL), so two workers never take the same round.
* **Modes.** ``inprocess``: :class:`TrainerWorker` runs :func:`worker_main` in a child process
  (spawned, not a daemon so that its validation can drive routes in processes of its own, at a
  lower OS priority and with few torch threads: on two cores the GIL and the CPU
  then never starve the 15 Hz loop); the parent watches it, marks the rounds of a dead child
  failed (:func:`storage.lifecycle.recover`) and starts a new one. ``external``: ``hilobc
  trainer --db URL`` runs :func:`worker_main` itself (the docker-compose service).
* **The jobs.** What a round does (D_EH, train, validate against pi_opt, promote) is the
  online rounds' logic, which lives in the workflow layer above this one; the caller injects it
  as :class:`Jobs` (``workflow.jobs.JOBS``), so this module imports nothing above ``trainer``.
* **Evaluations** queued by ``POST /api/evaluations`` are claimed the same way, after the
  rounds, and run by the injected evaluation job.
* **Cancel.** A round whose metrics carry ``cancel_requested`` (``POST
  /api/training/rounds/{id}/cancel``) gets its stop event set; training stops at the next batch.
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import Engine, select

from storage.engine import is_sqlite, write_transaction
from storage.lifecycle import beat_s, heartbeat, lease_s, owner_token, queue_order, recover
from storage.models import Evaluation, TrainingRound

Job = Callable[[str, int, threading.Event], object]
"""``job(url, row_id, stop)``: runs one claimed row and records its outcome on it."""


@dataclass(frozen=True)
class Jobs:
    """What a worker runs, injected by its caller. Module-level functions, so that a spawned
    child receives them by reference."""

    round: Job
    """Runs a claimed training round."""
    evaluation: Job | None = None
    """Runs a claimed evaluation; None leaves evaluations queued for another worker."""


NICE = 10
"""How much lower the child's OS priority is than the server's."""
STOP_GRACE_S = 2.0
"""How long a stopping server waits for its trainer child before killing it [s] (a server's
SIGTERM must end within 3 s, issue "guard" 10)."""


def claim_next(engine: Engine, table: type = TrainingRound) -> int | None:
    """Claim the next queued row of ``table`` (rounds, or evaluations) for this process, in
    ``storage.lifecycle.queue_order`` (requested rounds first, then the oldest); its id, or
    None."""
    owner = owner_token()

    def claim(s):
        q = select(table).where(table.status == "queued")
        q = q.order_by(*queue_order(table)).limit(1)
        if not is_sqlite(engine):
            q = q.with_for_update(skip_locked=True)
        r = s.scalars(q).first()
        if r is None:
            return None
        r.status, r.owner, r.heartbeat_at = "running", owner, datetime.now(UTC)
        return r.id

    return write_transaction(engine, claim)


def cancel_requested(engine: Engine, round_id: int) -> bool:
    with engine.connect() as c:
        m = c.execute(
            select(TrainingRound.metrics).where(TrainingRound.id == round_id)
        ).scalar_one_or_none()
    return bool((m or {}).get("cancel_requested"))


@contextlib.contextmanager
def watching_round(
    engine: Engine, rid: int, stop: threading.Event, poll_s: float
) -> Iterator[threading.Event]:
    """The round's own stop event, set from a thread when the worker stops or a cancel is
    requested on the round (training then stops at its next batch)."""
    round_stop = threading.Event()

    def watch() -> None:
        while not round_stop.is_set():
            if stop.is_set() or cancel_requested(engine, rid):
                round_stop.set()
                return
            round_stop.wait(poll_s)

    w = threading.Thread(target=watch, name=f"round-{rid}-watch", daemon=True)
    w.start()
    try:
        yield round_stop
    finally:
        round_stop.set()
        w.join(5.0)


@contextlib.contextmanager
def holding_lease(engine: Engine, table: type, row_id: int) -> Iterator[None]:
    """Beat the row's heartbeat (``storage.lifecycle``) from a thread while the body runs, so
    a server or trainer on another host can tell that this one still works on it."""
    done = threading.Event()

    def beat() -> None:
        while not done.wait(beat_s()):
            with contextlib.suppress(Exception):  # a busy database: the next beat retries
                heartbeat(engine, table, row_id)

    t = threading.Thread(target=beat, name=f"lease-{table.__tablename__}-{row_id}", daemon=True)
    t.start()
    try:
        yield
    finally:
        done.set()
        t.join(5.0)


def worker_main(
    url: str,
    jobs: Jobs,
    stop: threading.Event | None = None,
    threads: int = 1,
    nice: int = 0,
    poll_s: float = 1.0,
    once: bool = False,
) -> None:
    """Claim and run rounds until ``stop`` is set (``once``: return after one round or when
    none is queued)."""
    import torch

    from storage.schema import open_database

    if nice:
        os.nice(nice)
    torch.set_num_threads(threads)
    stop = stop or threading.Event()
    from trainer.distributed import context

    engine = open_database(url)
    run = jobs.round
    ddp = context()  # under torchrun (hilobc trainer --distributed): rank 0 claims
    last_recover = time.monotonic()
    while not stop.is_set():
        if ddp.on:
            _distributed_step(engine, url, jobs, ddp, stop, poll_s)
            if once:
                return
            continue
        if time.monotonic() - last_recover > lease_s() / 2:
            # Fail what a trainer elsewhere left running (its lease ran out): the next queued
            # round is then free to run.
            with contextlib.suppress(Exception):
                recover(engine)
            last_recover = time.monotonic()
        rid = claim_next(engine)
        if rid is None:
            eid = claim_next(engine, Evaluation) if jobs.evaluation else None
            if eid is not None:
                # the job records its failure on the row
                with contextlib.suppress(Exception), holding_lease(engine, Evaluation, eid):
                    jobs.evaluation(url, eid, stop)
                if once:
                    return
                continue
            if once:
                return
            stop.wait(poll_s)
            continue
        try:
            with watching_round(engine, rid, stop, poll_s) as round_stop, \
                    holding_lease(engine, TrainingRound, rid):  # fmt: skip
                run(url, rid, round_stop)
        except Exception:  # noqa: BLE001  (the job records its own failure on the round)
            pass
        if once:
            return


def _distributed_step(
    engine: Engine, url: str, jobs: Jobs, ddp, stop: threading.Event, poll_s: float
) -> None:
    """One turn of a distributed trainer: rank 0 recovers, claims and tells the others; every
    rank trains the claimed round (rank 0 validates and records); rank 0 alone runs a queued
    evaluation. An error mid-round ends the process: torchrun stops the other ranks, which
    would otherwise wait in a collective."""
    rid = None
    if ddp.main:
        with contextlib.suppress(Exception):
            recover(engine)
        rid = claim_next(engine)
    rid = ddp.broadcast(rid)
    if rid is None:
        if ddp.main and jobs.evaluation:
            eid = claim_next(engine, Evaluation)
            if eid is not None:
                with contextlib.suppress(Exception), holding_lease(engine, Evaluation, eid):
                    jobs.evaluation(url, eid, stop)
                return
        stop.wait(poll_s)
        return
    lease = holding_lease(engine, TrainingRound, rid) if ddp.main else contextlib.nullcontext()
    with watching_round(engine, rid, stop, poll_s) as round_stop, lease:
        out = jobs.round(url, rid, round_stop)
        if ddp.main and out is None and not round_stop.is_set():
            raise RuntimeError(f"round {rid} failed (recorded on the round); stopping the "
                               "distributed trainer so that no rank waits in a collective")  # fmt: skip


def _child(url: str, jobs: Jobs, threads: int, nice: int, poll_s: float, parent: int) -> None:
    """The ``inprocess`` trainer's process. It is stopped by SIGTERM (no multiprocessing lock
    or event is shared with the parent: a child killed while holding one would deadlock the
    parent's next use of it), ignores the terminal's Ctrl-C (the parent stops it cleanly), and
    stops by itself when the parent is gone."""
    ev = threading.Event()
    got = [False]
    # A signal handler takes no lock (a second signal inside Event.set would deadlock on the
    # Event's own lock): it sets a flag, and this thread turns it into the stop event.
    signal.signal(signal.SIGTERM, lambda *_: got.__setitem__(0, True))
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def orphaned() -> None:
        while not ev.wait(0.2):
            if got[0] or os.getppid() != parent:
                ev.set()

    threading.Thread(target=orphaned, daemon=True).start()
    worker_main(url, jobs, ev, threads, nice, poll_s)


class TrainerWorker:
    """The ``inprocess`` trainer: one child process, restarted if it dies (see the module
    docstring). ``restarts`` counts the children that died."""

    def __init__(
        self,
        url: str,
        engine: Engine,
        jobs: Jobs,
        threads: int = 1,
        nice: int = NICE,
        poll_s: float = 1.0,
    ) -> None:
        self.url, self.engine, self.jobs = url, engine, jobs
        self.threads, self.nice, self.poll_s = threads, nice, poll_s
        self._ctx = mp.get_context("spawn")
        self._stop = threading.Event()
        self.proc: mp.process.BaseProcess | None = None
        self.restarts = 0
        self._watch_stop = threading.Event()
        self._watch = threading.Thread(target=self._watch_loop, name="trainer-watch", daemon=True)

    def _spawn(self) -> None:
        self.proc = self._ctx.Process(
            target=_child,
            args=(self.url, self.jobs, self.threads, self.nice, self.poll_s, os.getpid()),
            name="hilobc-trainer",
            # Not a daemon: a round's validation drives routes in a pool of its own processes,
            # which a daemonic process may not have. The child still ends with this process:
            # stop() at exit (atexit, below) or, if this one is killed, its orphan watch.
            daemon=False,
        )
        self.proc.start()

    def start(self) -> None:
        # Before multiprocessing's own exit hook, which would wait for the child (atexit runs
        # the last registered first).
        atexit.register(self.stop)
        self._spawn()
        self._watch.start()

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def _watch_loop(self) -> None:
        while not self._watch_stop.wait(1.0):
            if self.proc is not None and not self.proc.is_alive() and not self._stop.is_set():
                self.proc.join(0.1)
                self.restarts += 1
                # Its running round is failed; the served model is not touched.
                with contextlib.suppress(Exception):  # the next look retries
                    recover(self.engine)
                time.sleep(min(30.0, 2.0 * self.restarts))
                if not self._stop.is_set():
                    self._spawn()

    def stop(self, timeout: float = STOP_GRACE_S) -> None:
        """Ask the child to stop (SIGTERM: a round in training stops at its next batch and is
        marked aborted, an evaluation within an episode step), then kill it if it has not
        within ``timeout`` (what it was running is then marked failed)."""
        atexit.unregister(self.stop)
        self._stop.set()
        self._watch_stop.set()
        if self.proc is not None and self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(5.0)
                with contextlib.suppress(Exception):
                    recover(self.engine)  # the round it was running is marked failed
        if self._watch.is_alive():
            self._watch.join(2.0)
