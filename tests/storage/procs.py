"""Worker processes for the storage fault tests (run as ``python -m tests.storage.procs``)."""

from __future__ import annotations

import sys
import time

from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from storage.engine import make_engine, write_transaction
from storage.models import Episode, Frame, TrainingRound
from storage.writer import FrameWriter
from tests.storage.helpers import row


def _new_episode(engine) -> int:
    def add(s):
        e = Episode(route="tiny-00", agent="weak", mode="live")
        s.add(e)
        s.flush()
        return e.id

    return write_transaction(engine, add)


def writer(url: str, seconds: float) -> None:
    """Server-like: stream frames through a FrameWriter; print the committed count after every
    flush (those frames are durable: the test kills us and checks they survived)."""
    engine = make_engine(url)
    ep = _new_episode(engine)
    w = FrameWriter(engine, batch=32, flush_interval=0.02)
    i = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        for _ in range(16):
            w.submit(row(ep, i, labelled=(i % 5 == 0), images=True))
            i += 1
        if w.flush(10):
            print(f"committed {ep} {i}", flush=True)
    w.close()
    locked = w.stats.errors
    print(f"done locked={locked}", flush=True)


def trainer(url: str, seconds: float) -> None:
    """Trainer-like: read frames and write training rounds (read-then-write transactions)."""
    engine = make_engine(url)
    unhandled = 0
    n = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        try:
            with engine.connect() as c:
                total = c.execute(select(func.count()).select_from(Frame)).scalar_one()
                c.execute(select(Frame.a_human).where(Frame.intervention != "none").limit(64)).all()

            def add_round(s, total=total):
                s.add(
                    TrainingRound(
                        trigger="capacity", status="queued", dataset_snapshot={"frames": total}
                    )
                )
                return s.execute(select(func.count()).select_from(TrainingRound)).scalar_one()

            write_transaction(engine, add_round)
            n += 1
        except OperationalError as e:
            if "locked" in str(e).lower():
                unhandled += 1
            else:
                raise
        time.sleep(0.01)
    print(f"done rounds={n} locked={unhandled}", flush=True)


if __name__ == "__main__":
    role, url, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    {"writer": writer, "trainer": trainer}[role](url, seconds)
