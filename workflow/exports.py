"""The dataset export behind ``GET /api/dataset/export`` (issue "guard" 8).

An export reads every frame with its JPEGs: run in the server's process it took the GIL and
a core from the 15 Hz loop (three at once cut it to 2.2 ticks/s). So here:

* it runs in a child process at a lower OS priority (``NICE``), never on the loop's budget;
* one at a time: a request for the export already being written waits for it and gets the
  same file; a request for another one while it runs is refused (:class:`ExportBusy`, 409);
* only what is asked for (``table``, ``images``: :func:`storage.export.export_parquet`);
* reused while it is current: an export whose :func:`storage.export.fingerprint` still
  matches the database is served again without reading a frame.

Files live in a private temporary directory for the server's lifetime; the two newest
generations of each kind are kept (an older file may still be streaming to a client).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import tempfile
import threading
import traceback
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import Engine

from storage.export import ExportError, fingerprint

NICE = 10
"""How much lower the export child's OS priority is than the server's."""
TIMEOUT_S = 900.0
"""An export child still running after this long is killed [s]."""


class ExportBusy(RuntimeError):
    """Another export is being written (try again when it is done)."""


@dataclass(frozen=True)
class ExportKey:
    table: str
    """``frames`` or ``episodes``."""
    images: bool
    """Whether the frames carry the three JPEG columns."""


def _child(url: str, out: str, table: str, images: bool, nice: int, parent: int) -> None:
    """The export's process: lower priority, one thread for the numeric libraries, and it
    ends itself when the server is gone (a SIGKILLed server leaves no export running)."""
    os.nice(nice)

    def orphaned() -> None:
        import time

        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=orphaned, daemon=True).start()
    from storage.engine import make_engine
    from storage.export import export_parquet

    try:
        eng = make_engine(url, create=False)
        export_parquet(eng, out, tables=(table,), images=images)
    except Exception as e:  # noqa: BLE001  (reported to the parent in one line)
        Path(out, "error.txt").write_text(f"{type(e).__name__}: {e}"[:500])
        traceback.print_exc()
        os._exit(2)


class Exports:
    """The export service (module docstring); ``hits`` counts exports served again."""

    def __init__(self, url: str, engine: Engine, nice: int = NICE) -> None:
        self.url, self.engine, self.nice = url, engine, nice
        self.root = Path(tempfile.mkdtemp(prefix="hilobc-exports-"))
        self.hits = self.runs = 0
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._running: ExportKey | None = None
        self._done: dict[ExportKey, list[tuple[str, Path]]] = {}
        """Per kind, (fingerprint, file) of its latest generations, newest last."""
        self._gen = 0

    def get(self, table: str, images: bool = True) -> Path:
        """The export file for ``table``: a current one, the one being written, or a new one.
        Raises :class:`ExportBusy` or :class:`storage.export.ExportError`."""
        key = ExportKey(table, images)
        fp = fingerprint(self.engine)
        with self._cond:
            for have, path in reversed(self._done.get(key, [])):
                if have == fp and path.exists():
                    self.hits += 1
                    return path
            if self._running is not None and self._running != key:
                raise ExportBusy(
                    f"an export of {self._running.table} is being written; try again shortly"
                )
            if self._running == key:  # the same export: wait for it and share its file
                gen = self._gen
                while self._running == key and self._gen == gen:
                    self._cond.wait(1.0)
                got = self._done.get(key, [])
                if got and got[-1][1].exists():
                    return got[-1][1]
                raise ExportError("the export this request waited for failed")
            self._running = key
        try:
            path = self._run(key, fp)
            with self._cond:
                kept = self._done.setdefault(key, [])
                kept.append((fp, path))
                for _, old in kept[:-2]:
                    shutil.rmtree(old.parent, ignore_errors=True)
                del kept[:-2]
            return path
        finally:
            with self._cond:
                self._running = None
                self._gen += 1
                self._cond.notify_all()

    def _run(self, key: ExportKey, fp: str) -> Path:
        self.runs += 1
        out = self.root / f"{key.table}-{'img' if key.images else 'noimg'}-{fp[:12]}-{self.runs}"
        out.mkdir()
        proc = mp.get_context("spawn").Process(
            target=_child,
            args=(self.url, str(out), key.table, key.images, self.nice, os.getpid()),
            name=f"export-{key.table}",
            daemon=True,
        )
        proc.start()
        proc.join(TIMEOUT_S)
        if proc.is_alive():
            proc.kill()
            proc.join(5.0)
            shutil.rmtree(out, ignore_errors=True)
            raise ExportError(f"the export took over {TIMEOUT_S:g} s and was stopped")
        path = out / f"{key.table}.parquet"
        if proc.exitcode != 0 or not path.exists():
            err = out / "error.txt"
            why = err.read_text() if err.exists() else f"the export process exited {proc.exitcode}"
            shutil.rmtree(out, ignore_errors=True)
            raise ExportError(f"export failed, nothing written: {why}")
        return path

    def close(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)
