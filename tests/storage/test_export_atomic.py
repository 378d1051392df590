"""Export is atomic: a database error or a SIGKILL mid-export leaves the previous export intact
and no partial file; the export carries every episode's status."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from sqlalchemy import event
from sqlalchemy.exc import OperationalError

from storage.engine import write_transaction
from storage.export import ExportError, export_parquet
from storage.models import Episode
from storage.writer import FrameWriter
from tests.storage.helpers import row

ROOT = Path(__file__).resolve().parents[2]


def _fill(engine, episodes: int = 3, frames: int = 400) -> None:
    for status in ["finished", "aborted", "running"][:episodes]:

        def add(s, status=status):
            e = Episode(route="tiny-00", agent="weak", mode="headless", status=status)
            s.add(e)
            s.flush()
            return e.id

        ep = write_transaction(engine, add)
        w = FrameWriter(engine)
        for i in range(frames):
            w.submit(row(ep, i, labelled=i % 7 == 0, images=True))
        assert w.close()


def test_export_carries_status_and_end_time(engine, tmp_path):
    _fill(engine, frames=20)
    export_parquet(engine, tmp_path)
    eps = pq.read_table(tmp_path / "episodes.parquet").to_pylist()
    assert [e["status"] for e in eps] == ["finished", "aborted", "running"]
    assert {"started_at", "ended_at"} <= set(eps[0])
    fr = (
        pq.read_table(tmp_path / "frames.parquet", columns=["episode_status"]).column(0).to_pylist()
    )
    assert set(fr) == {"finished", "aborted", "running"}


def test_a_database_error_mid_export_keeps_the_previous_files(engine, tmp_path):
    _fill(engine)
    export_parquet(engine, tmp_path, chunk=100)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    selects = 0

    @event.listens_for(engine, "before_cursor_execute")
    def fail_later(conn, cursor, statement, *args):
        nonlocal selects
        if statement.lstrip().upper().startswith("SELECT") and "frames" in statement:
            selects += 1
            if selects == 4:
                raise OperationalError(statement, {}, Exception("disk I/O error"))

    with pytest.raises(ExportError, match="nothing written.*disk I/O error"):
        export_parquet(engine, tmp_path, chunk=100)
    event.remove(engine, "before_cursor_execute", fail_later)
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after == before  # same files, same bytes, no temporary file left


_SLOW_EXPORT = """
import sys, time
from sqlalchemy import event
from storage.engine import make_engine
from storage.export import export_parquet
engine = make_engine(sys.argv[1], create=False)
@event.listens_for(engine, "before_cursor_execute")
def slow(*a):
    print("chunk", flush=True)
    time.sleep(0.05)
export_parquet(engine, sys.argv[2], chunk=20)
"""


@pytest.mark.process
def test_sigkill_mid_reexport_keeps_the_previous_export(sqlite_url, tmp_path):
    from storage.schema import open_database

    engine = open_database(sqlite_url)
    _fill(engine)
    out = tmp_path / "out"
    export_parquet(engine, out)
    good = (out / "frames.parquet").read_bytes()
    for attempt in range(3):
        p = subprocess.Popen(
            [sys.executable, "-c", _SLOW_EXPORT, sqlite_url, str(out)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        for _ in range(5 + 10 * attempt):  # well into the frames
            assert p.stdout.readline(), p.stderr.read()
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        assert (out / "frames.parquet").read_bytes() == good
        assert pq.read_table(out / "frames.parquet").num_rows == 1200
    assert any(p.name.startswith(".") for p in out.iterdir())  # the killed exports' leftovers
    export_parquet(engine, out)  # the next export removes them
    assert sorted(p.name for p in out.iterdir()) == ["episodes.parquet", "frames.parquet"]


def test_cli_export_refuses_an_empty_out(tmp_path, capsys):
    from tests.server.helpers import cli

    p = cli(capsys, "export", "--db", str(tmp_path / "x.db"), "--out", "", check=False)
    assert p.returncode == 2 and "--out" in p.stderr


def test_only_finished_episodes_are_scored_drives(engine):
    from storage.datasets import d_init, scored_episodes

    _fill(engine, frames=10)
    assert [r[0] for r in scored_episodes(engine)] == [1]  # finished; not aborted or running
    # ... while the frames of all three stay in the datasets (agent 'weak': D_IA holds the
    # labelled ones of every status).
    from storage.datasets import d_ia

    assert {r[1] for r in d_ia(engine)} == {1, 2, 3}
    assert d_init(engine) == []
