"""Long jobs over process pools that stop cleanly and never outlive their command.

Used by every command that fans routes out to worker processes (``eval``, ``collect``, the
D_Init step of ``pretrain``). Generic: nothing here knows about routes or databases.

**Stopping.** :func:`install_stop_handlers` turns SIGINT and SIGTERM in the main process into
:class:`JobStopped` (SIGINT no longer raises ``KeyboardInterrupt`` mid-statement; the command
prints one line and exits 128 + signal, 130 or 143). :func:`run_pool` then sets a shared stop
flag; each worker's job checks :func:`stop_requested` once per frame, abandons its episode
(which its own code marks aborted, after flushing what it committed) and returns. Queued jobs
are cancelled. Workers still busy after ``grace`` seconds are killed.

**Workers.** Started with ``spawn``, so each is a direct child of the command. They ignore
SIGINT (Ctrl-C reaches the whole process group; the parent alone decides) and turn SIGTERM into
the stop flag. They exit by themselves when the parent dies: Linux's parent-death signal, and a
watchdog thread that polls the parent pid and the shared flag every 0.2 s. After the parent's
death a worker gets ``ORPHAN_GRACE`` seconds to finish aborting its episode, then exits, so no
job lives on (the old pool started new episodes after its parent was gone).

**Errors.** An exception in a job is re-raised in the parent as :class:`JobError` with the
job's label and one line of reason; the other workers are stopped as for a signal.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

ORPHAN_GRACE = 20.0
"""Seconds an orphaned worker gets to mark its episode aborted before it exits."""
_PR_SET_PDEATHSIG = 1

_STOP = threading.Event()
_BUSY = threading.Event()


class SharedCounter:
    """A count shared by every worker of a pool (a collection-wide budget, say): ``take()``
    atomically spends one unit if any is left. Backed by a locked ``multiprocessing.Value``
    from the ``spawn`` context, handed to workers when they start (:func:`run_pool`'s
    ``counters``), and read back by the parent."""

    def __init__(self, initial: int) -> None:
        if initial < 0:
            raise ValueError("a shared counter starts at >= 0")
        self.initial = int(initial)
        self._v = mp.get_context("spawn").Value("q", int(initial))

    def take(self) -> bool:
        with self._v.get_lock():
            if self._v.value <= 0:
                return False
            self._v.value -= 1
            return True

    @property
    def left(self) -> int:
        return int(self._v.value)

    @property
    def used(self) -> int:
        return self.initial - self.left


_COUNTERS: dict[str, SharedCounter] = {}


def shared_counter(name: str) -> SharedCounter | None:
    """The counter ``name`` of the pool this job runs in (None if the pool has none)."""
    return _COUNTERS.get(name)


class JobStopped(Exception):
    """The job was asked to stop by a signal (``signum``)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class JobError(RuntimeError):
    """A job failed in a worker; the message names the job and the reason."""


def stop_requested() -> threading.Event:
    """Set when this process's job should stop (in a worker, or in-process after a signal)."""
    return _STOP


def _raise_stop(signum: int, _frame: object) -> None:
    _STOP.set()
    raise JobStopped(signum)


def install_stop_handlers() -> None:
    """SIGINT and SIGTERM raise :class:`JobStopped` in the main thread (and set the stop flag)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _raise_stop)
        signal.signal(signal.SIGTERM, _raise_stop)


def effective_workers(requested: int, n_jobs: int) -> int:
    """``requested`` capped at the number of jobs and of cores (at least 1)."""
    return max(1, min(requested, n_jobs, os.cpu_count() or 1))


def _set_parent_death_signal() -> None:
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):  # the watchdog covers it
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


_SIGNALLED = False
"""Set by a worker's SIGTERM handler. A handler must take no lock: a second signal arriving
while the first handler is inside ``Event.set`` re-entered it and deadlocked the worker on the
Event's own lock (seen: a worker outliving its killed parent). The watchdog thread turns this
flag into the stop Event."""


def _on_sigterm(*_: object) -> None:
    global _SIGNALLED
    _SIGNALLED = True


def _watchdog(shared_stop: Any, parent: int) -> None:
    while True:
        orphaned = os.getppid() != parent
        if orphaned or _SIGNALLED or shared_stop.is_set():
            _STOP.set()
        if orphaned:
            deadline = time.monotonic() + ORPHAN_GRACE
            while _BUSY.is_set() and time.monotonic() < deadline:
                time.sleep(0.05)
            os._exit(0)
        time.sleep(0.2)


def _init_worker(
    shared_stop: Any, parent: int, threads: int, counters: dict[str, SharedCounter]
) -> None:
    _COUNTERS.update(counters)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    _set_parent_death_signal()
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(0)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    threading.Thread(target=_watchdog, args=(shared_stop, parent), daemon=True).start()


def _call(fn: Callable[[Any], Any], job: Any) -> Any:
    if _STOP.is_set() or _SIGNALLED:
        return None  # stopping: start no new work
    _BUSY.set()
    try:
        return fn(job)
    except Exception as e:  # noqa: BLE001  (crosses the process boundary as one line)
        raise JobError(
            f"{type(e).__name__}: {e}" if not isinstance(e, JobError) else str(e)
        ) from None
    finally:
        _BUSY.clear()


def run_pool(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    workers: int,
    on_result: Callable[[Any], None] | None = None,
    label: Callable[[Any], str] = str,
    grace: float = 15.0,
    threads: int = 1,
    counters: dict[str, SharedCounter] | None = None,
    backend: str = "local",
) -> list[Any]:
    """Run ``fn(job)`` for each job in ``workers`` processes (in this process when
    ``workers <= 1``) and return the results in completion order, calling ``on_result`` on each
    as it arrives. ``fn`` must be a module-level function; a result of ``None`` (a job skipped
    because of a stop) is left out.

    ``backend="ray"`` runs each job as a Ray task instead (:func:`run_ray`): on the cluster at
    ``RAY_ADDRESS``, or a local Ray with ``workers`` CPUs.

    ``counters`` are shared by every job (:func:`shared_counter` finds them by name).

    Raises :class:`JobStopped` after a signal and :class:`JobError` when a job fails, in both
    cases after the workers have stopped (see the module docstring)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        return run_ray(fn, jobs, workers, on_result, label, threads, counters)
    results: list[Any] = []
    counters = counters or {}

    def take(out: Any) -> None:
        if out is not None:
            results.append(out)
            if on_result is not None:
                on_result(out)

    if workers <= 1 or len(jobs) <= 1:
        _COUNTERS.update(counters)
        try:
            for job in jobs:
                if _STOP.is_set():
                    raise JobStopped(signal.SIGTERM)
                try:
                    out = fn(job)
                except (JobStopped, JobError):
                    raise
                except Exception as e:  # noqa: BLE001
                    raise JobError(f"{label(job)}: {type(e).__name__}: {e}") from None
                take(out)
            if _STOP.is_set() and len(results) < len(jobs):
                raise JobStopped(signal.SIGTERM)  # the last job stopped: no partial result
        finally:
            for k in counters:
                _COUNTERS.pop(k, None)
        return results
    ctx = mp.get_context("spawn")
    shared_stop = ctx.Event()
    ex = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(shared_stop, os.getpid(), threads, counters),
    )
    futs: dict[Future, Any] = {}
    pending: set[Future] = set()
    try:
        futs = {ex.submit(_call, fn, j): j for j in jobs}
        pending = set(futs)
        while pending:
            # A stop set by another thread of this process (an evaluation cancelled through
            # the API) reaches the workers too; a signal raises JobStopped in the main thread.
            if _STOP.is_set():
                raise JobStopped(signal.SIGTERM)
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for f in done:
                if f.cancelled():
                    continue
                e = f.exception()
                if e is not None:
                    raise JobError(f"{label(futs[f])}: {e}")
                take(f.result())
        if _STOP.is_set() and len(results) < len(jobs):
            raise JobStopped(signal.SIGTERM)  # a job stopped: no partial result
    except BaseException as e:
        shared_stop.set()
        _STOP.set()
        _drain(ex, pending, grace)
        if isinstance(e, JobError | JobStopped):
            raise e from None
        raise
    finally:
        ex.shutdown(wait=True, cancel_futures=True)
    return results


BACKENDS = ("local", "ray")
RAY_MISSING = "the ray backend needs Ray: pip install '.[ray]' (or use --backend local)"


def _ray_task(fn: Callable[[Any], Any], job: Any, threads: int) -> Any:
    """A job inside a Ray worker, with torch and BLAS held to ``threads`` as in a local one."""
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[k] = str(threads)
    with contextlib.suppress(ImportError):
        import torch

        torch.set_num_threads(threads)
    return fn(job)


def run_ray(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    workers: int,
    on_result: Callable[[Any], None] | None = None,
    label: Callable[[Any], str] = str,
    threads: int = 1,
    counters: dict[str, SharedCounter] | None = None,
) -> list[Any]:
    """:func:`run_pool` on Ray: one task (one CPU) per job, results in completion order.

    Ray is joined as it is: an initialised Ray (``ray.init`` by the caller), else the cluster
    at ``RAY_ADDRESS``, else a local Ray with ``workers`` CPUs, shut down afterwards. Shared
    counters (a collection-wide ``--budget``) live in this machine's shared memory and are
    refused here. A signal or a failed job cancels the tasks still queued or running; a
    cancelled collection task's episode is then left ``running`` until a recovery pass."""
    try:
        import ray
    except ImportError:
        raise JobError(RAY_MISSING) from None
    if counters:
        raise JobError("a shared counter (a collection-wide --budget) works with the local "
                       "backend only; use --backend local")  # fmt: skip
    started = False
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        ray.init(address=address, num_cpus=None if address else max(1, workers),
                 include_dashboard=False, logging_level="WARNING", log_to_driver=False)  # fmt: skip
        started = True
    results: list[Any] = []
    task = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
    refs = {task.remote(fn, j, threads): j for j in jobs}
    pending = list(refs)
    try:
        while pending:
            if _STOP.is_set():
                raise JobStopped(signal.SIGTERM)
            done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for r in done:
                try:
                    out = ray.get(r)
                except ray.exceptions.RayTaskError as e:
                    cause = e.cause if e.cause is not None else e
                    raise JobError(f"{label(refs[r])}: {type(cause).__name__}: {cause}") from None
                if out is not None:
                    results.append(out)
                    if on_result is not None:
                        on_result(out)
    except BaseException:
        for r in pending:
            with contextlib.suppress(Exception):
                ray.cancel(r, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
    return results


def _drain(ex: ProcessPoolExecutor, pending: set[Future], grace: float) -> None:
    """Cancel queued jobs, give running ones ``grace`` seconds to abort, then kill them."""
    for f in pending:
        f.cancel()
    # A second Ctrl-C while draining should not raise again out of this cleanup.
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    hurry = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for s in old:
            signal.signal(s, lambda *_: hurry.set())
    try:
        deadline = time.monotonic() + grace
        running = {f for f in pending if not f.cancelled()}
        while running and time.monotonic() < deadline and not hurry.is_set():
            _, running = wait(running, timeout=0.1)
        if running or hurry.is_set():
            for p in list(getattr(ex, "_processes", {}).values()):
                if p.is_alive():
                    p.kill()
    finally:
        if threading.current_thread() is threading.main_thread():
            for s, h in old.items():
                signal.signal(s, h)
