"""hilobc db / collect / export as real processes, against a real SQLite file."""

import json
import sqlite3
import subprocess
import sys

import pyarrow.parquet as pq


def _run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(
        [sys.executable, "-m", "server.cli", *args], capture_output=True, text=True, timeout=600
    )
    if check:
        assert p.returncode == 0, p.stderr
    return p


def test_collect_then_export_round_trip(tmp_path):
    db = tmp_path / "x.db"
    url = f"sqlite:///{db}"
    out = _run(
        "collect",
        "--suite",
        "tiny-02,tiny-03",
        "--agent",
        "weak",
        "--supervisor",
        "experienced",
        "--db",
        url,
    )
    assert "collected 2 episodes" in out.stdout
    con = sqlite3.connect(db)
    n_frames = con.execute("select count(*) from frames").fetchone()[0]
    n_iv = con.execute("select count(*) from frames where intervention != 'none'").fetchone()[0]
    assert con.execute("select count(*) from episodes where ds is not null").fetchone()[0] == 2
    assert n_frames > 100 and n_iv > 0
    # Every labelled frame has a_human and images.
    bad = con.execute(
        "select count(*) from frames where intervention != 'none' and (a_human is null or img_middle is null)"
    ).fetchone()[0]
    assert bad == 0
    con.close()
    exp = tmp_path / "export"
    _run("export", "--db", url, "--out", str(exp), "--format", "parquet")
    t = pq.read_table(exp / "frames.parquet")
    assert t.num_rows == n_frames
    assert sum(1 for v in t.column("intervention").to_pylist() if v != "none") == n_iv
    img = t.column("img_left")[0].as_py()
    assert img[:2] == b"\xff\xd8"
    eps = pq.read_table(exp / "episodes.parquet")
    assert eps.num_rows == 2 and set(eps.column("route").to_pylist()) == {"tiny-02", "tiny-03"}
    json.loads(eps.column("infractions")[0].as_py())


def test_db_upgrade_and_unknown_revision_refused(tmp_path):
    db = tmp_path / "y.db"
    url = f"sqlite:///{db}"
    assert "at revision" in _run("db", "upgrade", "--db", url).stdout
    con = sqlite3.connect(db)
    con.execute("update alembic_version set version_num = 'zzzz'")
    con.commit()
    con.close()
    p = _run("export", "--db", url, "--out", str(tmp_path / "e"), check=False)
    assert p.returncode == 2 and "unknown revision 'zzzz'" in p.stderr
    p = _run("collect", "--suite", "tiny-01", "--agent", "weak", "--db", url, check=False)
    assert p.returncode == 2 and "unknown revision" in p.stderr


def test_collect_bad_input(tmp_path):
    url = f"sqlite:///{tmp_path / 'z.db'}"
    p = _run("collect", "--suite", "tiny-99", "--agent", "weak", "--db", url, check=False)
    assert p.returncode == 2 and "unknown route" in p.stderr
    p = _run("export", "--db", url, "--out", str(tmp_path / "e"), "--format", "csv", check=False)
    assert p.returncode == 2 and "parquet" in p.stderr
