"""The command line at its edges: what users type, and what they pipe the output into."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.server.helpers import run_cli
from tests.storage.conftest import NO_PG, PG_URL

ROOT = Path(__file__).resolve().parents[2]


def _one_error(p: subprocess.CompletedProcess, code: int, *needles: str) -> None:
    assert p.returncode == code, (p.returncode, p.stderr[-1500:])
    assert "Traceback" not in p.stderr, p.stderr[-1500:]
    for n in needles:
        assert n in p.stderr, p.stderr[-1500:]


def test_agents_come_from_the_registry_only():
    p = run_cli("drive", "--route", "tiny-00", "--agent", "this:x", check=False)
    _one_error(p, 2, "unknown agent 'this:x'", "learned")
    assert "Beautiful is better" not in p.stdout + p.stderr  # nothing was imported


@pytest.mark.parametrize(
    "args, needle",
    [
        (("drive", "--route", "tiny-\u0660\u0660"), "unknown route"),
        (("drive", "--route", "tiny-00", "--supervisor", ""), "unknown supervisor ''"),
        (
            ("eval", "--suite", "tiny-00", "--agent", "weak", "--supervisor", ""),
            "unknown supervisor",
        ),
        (("drive", "--route", "tiny-00", "--seed", str(2**63)), "expected a seed in 0.."),
        (("collect", "--suite", "tiny-00", "--agent", "weak", "--seed", "-1"), "expected a seed"),
        (
            ("drive", "--route", "tiny-00", "--agent", "weak", "--model", "x.safetensors"),
            "no such checkpoint",
        ),
        (("drive", "--route", "tiny-00", "--agent", "weak", "--model", "active"), "add --db URL"),
        (("train", "--db", "x.db", "--backbone", "vgg"), "unknown backbone 'vgg'"),
        (("pretrain", "--db", "x.db", "--window", "100"), "window must be an integer in 1..64"),
        (
            ("rounds", "--agent", "expert", "--supervisor", "experienced", "--rounds", "1"),
            "must be a base agent",
        ),
        (
            ("rounds", "--agent", "weak", "--supervisor", "nobody", "--rounds", "1"),
            "unknown supervisor",
        ),
        (("drive", "--route", "tiny-00", "--gate-p-to", "0.5"), "need a base agent with --model"),
        (
            (
                "drive",
                "--route",
                "tiny-00",
                "--agent",
                "learned",
                "--model",
                "pi0",
                "--gate-p-to",
                "0.5",
            ),
            "--agent learned drives alone",
        ),  # fmt: skip
        (
            ("drive", "--route", "tiny-00", "--model", "pi0", "--gate-uncertainty", "0.01"),
            "needs a model with a posterior",
        ),
        (("train", "--db", "x.db", "--mode", "bayes", "--prior-scale", "inf"), "finite"),
        (("drive", "--route", "tiny-00", "--model", "pi0", "--gate-p-to", "1.5"), "in (0, 1)"),
        (
            ("eval", "--suite", "tiny-00", "--agent", "weak", "--attention", "requests"),
            "--attention needs --supervisor",
        ),
        (("train", "--db", "x.db", "--prior-scale", "0.1"), "--prior-scale is for --mode bayes"),
        (("train", "--db", "x.db", "--mode", "bayes", "--prior-scale", "-1"), "prior_scale"),
    ],
)
def test_bad_values_are_refused(args, needle):
    _one_error(run_cli(*args, check=False), 2, needle)


def test_explicit_route_ids_are_canonical(tmp_path):
    db = tmp_path / "c.db"
    run_cli(
        "collect", "--suite", "s007/tiny-00", "--agent", "expert", "--no-images", "--db", str(db)
    )
    import sqlite3

    assert sqlite3.connect(db).execute("select route from episodes").fetchall() == [("s7/tiny-00",)]


def test_workers_are_capped_and_it_is_said(tmp_path):
    p = run_cli(
        "collect", "--suite", "tiny-00", "--agent", "expert", "--no-images",
        "--db", str(tmp_path / "w.db"), "--workers", "999",
    )  # fmt: skip
    assert "--workers 999 capped to 1 (1 routes" in p.stderr


def test_reading_commands_never_create_a_database(tmp_path):
    missing = tmp_path / "nonexistent" / "dir" / "x.db"
    for args in (
        ("export", "--db", f"sqlite:///{missing}", "--out", str(tmp_path / "o")),
        ("drive", "--route", "tiny-00", "--agent", "learned", "--db", f"sqlite:///{missing}"),
        ("train", "--db", str(missing)),
    ):
        _one_error(run_cli(*args, check=False), 2, "does not exist")
    assert not (tmp_path / "nonexistent").exists()


def test_uri_form_creates_no_file_directory(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "server.cli", "export", "--db", "sqlite:///file:x.db?mode=ro&uri=true", "--out", "o"],
        cwd=tmp_path, capture_output=True, text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    _one_error(p, 2, "does not exist")
    assert list(tmp_path.iterdir()) == []


def test_a_read_only_database_in_collect_workers_is_one_message(tmp_path):
    db = tmp_path / "ro.db"
    run_cli("db", "upgrade", "--db", str(db))
    p = run_cli(
        "collect", "--suite", "tiny-00,tiny-01", "--agent", "expert", "--no-images",
        "--db", f"sqlite:///file:{db}?mode=ro&uri=true", check=False,
    )  # fmt: skip
    _one_error(p, 1, "is read-only")
    assert [ln for ln in p.stderr.splitlines() if ln.startswith("hilobc: error")].__len__() == 1


def test_postgresql_passwords_never_appear(tmp_path):
    url = "postgresql://lab:s3cretpw@127.0.0.1:1/none"
    for args in (("export", "--db", url, "--out", str(tmp_path)), ("db", "revision", "--db", url)):
        p = run_cli(*args, check=False)
        assert p.returncode == 2 and "s3cretpw" not in p.stderr + p.stdout, p.stderr
        assert "Traceback" not in p.stderr


def test_a_plain_path_works_as_a_database(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "server.cli", "collect", "--suite", "tiny-00", "--agent", "expert",
         "--no-images", "--db", "data/x.db"],
        cwd=tmp_path, capture_output=True, text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-1500:]
    assert (tmp_path / "data" / "x.db").is_file()


@pytest.mark.skipif(not PG_URL, reason=NO_PG)
def test_the_plain_postgresql_url_runs_collect_and_export(tmp_path):
    from sqlalchemy import make_url

    from tests.storage.conftest import _fresh_pg

    _fresh_pg()
    plain = make_url(PG_URL).set(drivername="postgresql").render_as_string(hide_password=False)
    run_cli("collect", "--suite", "tiny-00", "--agent", "expert", "--db", plain)
    p = run_cli("export", "--db", plain, "--out", str(tmp_path))
    assert "exported 1 episodes" in p.stdout


def test_piped_tables_are_not_cut_to_80_columns():
    p = subprocess.run(
        f"{sys.executable} -m server.cli routes | cat", shell=True, cwd=ROOT, capture_output=True, text=True
    )  # fmt: skip
    rows = [ln for ln in p.stdout.splitlines() if "long-00" in ln]
    assert rows and "…" not in p.stdout and max(len(ln) for ln in p.stdout.splitlines()) > 80


def test_a_closed_pipe_is_not_a_traceback():
    p = subprocess.run(
        f"set -o pipefail; {sys.executable} -m server.cli routes --seed 3 --json | head -c 20",
        shell=True, executable="/bin/bash", cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert len(p.stdout) == 20 and "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr


def test_help_lists_choices_defaults_and_an_example():
    assert run_cli("--version").stdout.startswith("hilobc ")
    h = run_cli("collect", "--help").stdout
    for needle in ("weak", "experienced", "example:", "hilobc collect", "default: 2", "smoke ="):
        assert needle in h, needle
    assert "intervention frames" in run_cli("eval", "--help").stdout  # what --budget means
    assert "parquet" in run_cli("export", "--help").stdout


def test_models_command_lists_activates_and_rolls_back(tmp_path):
    import json as _json

    from storage import registry
    from storage.engine import write_transaction
    from storage.schema import open_database

    url = f"sqlite:///{tmp_path / 'm.db'}"
    e = open_database(url)
    ids = [
        write_transaction(
            e,
            lambda s, r=role, i=i: registry.register_in(
                s, f"/m/{i}.safetensors", "cd" * 32, {}, role=r
            ),
        )
        for i, role in enumerate(["pi0", "candidate"])
    ]
    rows = _json.loads(run_cli("models", "--db", url, "--json").stdout)
    assert [(r["id"], r["status"]) for r in rows] == [(ids[0], "active"), (ids[1], "candidate")]
    assert "active" in run_cli("models", "activate", str(ids[1]), "--db", url).stdout
    assert registry.active(e).id == ids[1]
    assert f"version {ids[0]} is active again" in run_cli("models", "rollback", "--db", url).stdout
    _one_error(
        run_cli("models", "activate", "42", "--db", url, check=False), 2, "no model version 42"
    )
    _one_error(run_cli("models", "rollback", "--db", url, check=False), 2, "first one activated")
    table = run_cli("models", "--db", url).stdout
    assert "rejected" in table and "pi0" in table
