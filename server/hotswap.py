"""Warm model updates for the live loop: load, verify and test off the loop thread, then hand
over through a one-slot mailbox that the loop empties at the top of a tick.

* :func:`load_verified` loads a checkpoint (its sha256 checked against the registry's record),
  and runs a test inference on a real observation; a failed load, a non-finite output or an
  exception refuses the model (:class:`SwapRefused`) and the old one keeps serving.
* :class:`ModelMailbox` holds at most one model; a newer offer replaces an older one that the
  loop has not taken yet.
* :class:`ModelWatcher` is the thread that notices a change of the registry's active model (a
  promotion by the trainer, an activation or a roll back over REST, polled every ``poll_s`` or
  at once when :meth:`ModelWatcher.poke` d) and offers the new one. It keeps the models it
  loaded, so a roll back to the previous version needs no load and lands on the next tick.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy import Engine

from sim.world.core import Observation
from storage import registry
from trainer.agent import ModelRef, load_policy
from trainer.policy import MobcPolicy


class SwapRefused(RuntimeError):
    """The model cannot serve (with the reason); the current one keeps driving."""


@dataclass(frozen=True)
class LoadedModel:
    policy: MobcPolicy
    version: int | None
    """Registry version id (None for a plain checkpoint path or a shipped model)."""
    label: str
    """What the session reports: ``v<id>`` or the path / shipped name."""
    sha256: str | None = None


def load_verified(ref: ModelRef, probe: Observation, label: str | None = None) -> LoadedModel:
    """Load and test a model on ``probe`` (an observation with cameras)."""
    try:
        pol = load_policy(ref)
    except Exception as e:  # noqa: BLE001  (any load failure refuses the model)
        raise SwapRefused(f"cannot load {ref.path}: {e}") from None
    try:
        pol.reset()
        a, p_to, unc = pol.act(probe)
        values = [a.steer, a.throttle, a.brake, p_to] + ([unc] if unc is not None else [])
        if not all(math.isfinite(float(v)) for v in values):
            raise SwapRefused(f"{ref.path}: non-finite output on the test inference")
    except SwapRefused:
        raise
    except Exception as e:  # noqa: BLE001  (a NaN action raises in Action's own checks)
        raise SwapRefused(f"{ref.path}: test inference failed: {e}") from None
    finally:
        pol.reset()
    name = label or (f"v{ref.version}" if ref.version is not None else ref.path)
    return LoadedModel(pol, ref.version, name, ref.sha256)


class ModelMailbox:
    """One slot, latest wins (see the module docstring)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._slot: LoadedModel | None = None
        self._none = False
        self.epoch = 0
        """Bumped by :meth:`pin`: an offer made for an older epoch is dropped."""

    def offer(self, model: LoadedModel | None, epoch: int | None = None) -> bool:
        """``None`` asks the loop to drive with the base agent alone. An offer for an older
        ``epoch`` (the watcher started loading before a session pinned a model) is dropped."""
        with self._lock:
            if epoch is not None and epoch != self.epoch:
                return False
            self._slot, self._none = model, model is None
            return True

    def pin(self) -> int:
        """A new epoch (a model chosen by hand, or following the registry again): pending
        and in-flight offers of the old one are void."""
        with self._lock:
            self.epoch += 1
            self._slot, self._none = None, False
            return self.epoch

    def take(self) -> tuple[bool, LoadedModel | None]:
        """(whether there was an offer, the model)."""
        with self._lock:
            if self._slot is None and not self._none:
                return False, None
            m, self._slot, self._none = self._slot, None, False
            return True, m


class ModelWatcher:
    """Follows the registry's active model (see the module docstring)."""

    def __init__(
        self,
        engine: Engine,
        mailbox: ModelMailbox,
        probe: Callable[[], Observation],
        served: Callable[[], int | None],
        poll_s: float = 1.0,
        keep: int = 3,
    ) -> None:
        self.engine, self.mailbox, self.probe, self.served = engine, mailbox, probe, served
        self.poll_s, self.keep = poll_s, keep
        self._cache: OrderedDict[int, LoadedModel] = OrderedDict()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.follow = True
        """False while a session pins a model (PUT /api/session with a path or shipped name)."""
        self.refused: dict[int, str] = {}
        """Versions refused, with the reason (never retried: a file does not heal)."""
        self.last_error: str | None = None
        self.swaps_offered = 0
        self._thread = threading.Thread(target=self._run, name="model-watcher", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(5.0)

    def poke(self) -> None:
        self._wake.set()

    def load(self, rec: registry.ModelRecord) -> LoadedModel:
        """A registry version, from the cache or loaded and verified."""
        if rec.id in self._cache:
            self._cache.move_to_end(rec.id)
            return self._cache[rec.id]
        m = load_verified(ModelRef(rec.checkpoint_path, rec.sha256, rec.id), self.probe())
        self._cache[rec.id] = m
        while len(self._cache) > self.keep:
            self._cache.popitem(last=False)
        return m

    def check(self) -> None:
        """One look at the registry; offers the active model if the loop serves another."""
        if not self.follow:
            return
        epoch = self.mailbox.epoch
        rec = registry.active(self.engine)
        if rec is None or rec.id == self.served() or rec.id in self.refused:
            return
        try:
            m = self.load(rec)
        except SwapRefused as e:
            self.refused[rec.id] = str(e)
            self.last_error = str(e)
            return
        if self.follow and self.mailbox.offer(m, epoch):
            self.swaps_offered += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.check()
            except Exception as e:  # noqa: BLE001  (a database hiccup: try again next poll)
                self.last_error = f"{type(e).__name__}: {e}"
            self._wake.wait(self.poll_s)
            self._wake.clear()
