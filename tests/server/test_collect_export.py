"""hilobc db / collect / export in this process (hilobc.cli.main), against a real SQLite file."""

import json
import sqlite3

import pyarrow.parquet as pq

from tests.server.helpers import cli


def test_collect_then_export_round_trip(tmp_path, capsys):
    db = tmp_path / "x.db"
    url = f"sqlite:///{db}"
    out = cli(
        capsys,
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
    cli(capsys, "export", "--db", url, "--out", str(exp), "--format", "parquet")
    t = pq.read_table(exp / "frames.parquet")
    assert t.num_rows == n_frames
    assert sum(1 for v in t.column("intervention").to_pylist() if v != "none") == n_iv
    img = t.column("img_left")[0].as_py()
    assert img[:2] == b"\xff\xd8"
    eps = pq.read_table(exp / "episodes.parquet")
    assert eps.num_rows == 2 and set(eps.column("route").to_pylist()) == {"tiny-02", "tiny-03"}
    json.loads(eps.column("infractions")[0].as_py())


def test_db_upgrade_and_unknown_revision_refused(tmp_path, capsys):
    db = tmp_path / "y.db"
    url = f"sqlite:///{db}"
    assert "at revision" in cli(capsys, "db", "upgrade", "--db", url).stdout
    con = sqlite3.connect(db)
    con.execute("update alembic_version set version_num = 'zzzz'")
    con.commit()
    con.close()
    p = cli(capsys, "export", "--db", url, "--out", str(tmp_path / "e"), check=False)
    assert p.returncode == 2 and "unknown revision 'zzzz'" in p.stderr
    p = cli(capsys, "collect", "--suite", "tiny-01", "--agent", "weak", "--db", url, check=False)
    assert p.returncode == 2 and "unknown revision" in p.stderr


def test_collect_bad_input(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'z.db'}"
    p = cli(capsys, "collect", "--suite", "tiny-99", "--agent", "weak", "--db", url, check=False)
    assert p.returncode == 2 and "unknown route" in p.stderr
    p = cli(
        capsys, "export", "--db", url, "--out", str(tmp_path / "e"), "--format", "csv", check=False
    )
    assert p.returncode == 2 and "parquet" in p.stderr


def test_noisy_expert_drives_are_labelled_with_the_experts_action(tmp_path, capsys):
    import numpy as np

    from storage.datasets import d_init, refs_of
    from storage.schema import open_database
    from trainer.dataset import FrameWindowDataset

    url = f"sqlite:///{tmp_path / 'n.db'}"
    cli(capsys, "collect", "--suite", "tiny-01", "--agent", "expert", "--noise", "0.2", "--db", url)
    cli(capsys, "collect", "--suite", "tiny-03", "--agent", "expert", "--db", url)
    con = sqlite3.connect(tmp_path / "n.db")
    assert con.execute("select mode from episodes order by id").fetchall() == [
        ("dart",),
        ("headless",),
    ]
    refs = refs_of(d_init(open_database(url)))
    assert {r.label_base for r in refs if r.episode_id == 1} == {True}
    # The D_EH split keeps the flag on both sides.
    from storage.datasets import d_eh_split

    val_eps = set()
    for seed in range(6):
        train, val = d_eh_split(open_database(url), val_fraction=0.5, seed=seed)
        val_eps |= {r.episode_id for r in val}
        for side in (train, val):
            assert all(r.label_base == (r.episode_id == 1) for r in side)
    assert 1 in val_eps
    assert {r.label_base for r in refs if r.episode_id == 2} == {False}
    ds = FrameWindowDataset(url, refs, window=1)
    rows = {
        r[0]: (json.loads(r[1]), json.loads(r[2]))
        for r in con.execute("select id, a_base, a_exec from frames")
    }
    perturbed = [i for i, r in enumerate(refs) if rows[r.frame_id][0] != rows[r.frame_id][1]]
    assert len(perturbed) > 5 and all(refs[i].episode_id == 1 for i in perturbed)
    for i in perturbed[:10]:
        a_base, a_exec = rows[refs[i].frame_id]
        label = ds[i]["action"].numpy()
        assert np.allclose(label, a_base) and not np.allclose(label, a_exec)
    # Bad noise values are refused with a reason.
    p = cli(
        capsys,
        "collect",
        "--suite",
        "tiny-01",
        "--agent",
        "expert",
        "--noise",
        "2",
        "--db",
        url,
        check=False,
    )
    assert p.returncode == 2 and "--noise" in p.stderr
