"""The command line at its edges: what users type, and what they pipe the output into.

The refusals run in this process (``hilobc.cli.main`` through :func:`tests.server.helpers.cli`);
two real processes check what only a process shows: the exit code and output through a pipe,
and a closed pipe."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.server.helpers import cli, run_cli
from tests.storage.conftest import PG_URL

ROOT = Path(__file__).resolve().parents[2]


def _one_error(p: subprocess.CompletedProcess, code: int, *needles: str) -> None:
    assert p.returncode == code, (p.returncode, p.stderr[-1500:])
    assert "Traceback" not in p.stderr, p.stderr[-1500:]
    for n in needles:
        assert n in p.stderr, p.stderr[-1500:]


@pytest.mark.process
def test_agents_come_from_the_registry_only():
    """A real process: the exit code, one error line, and nothing imported (``this`` prints)."""
    p = run_cli("drive", "--route", "tiny-00", "--agent", "this:x", check=False)
    _one_error(p, 2, "unknown agent 'this:x'", "learned")
    assert [ln for ln in p.stderr.splitlines() if ln.strip()] == [
        ln for ln in p.stderr.splitlines() if ln.startswith("hilobc: error")
    ]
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
        (
            ("drive", "--route", "tiny-00", "--model", "pi0", "--agree-steer", "0.25"),
            "--agree-steer / --max-hold-s are options of --fusion gate",
        ),
        (("drive", "--route", "tiny-00", "--side-yield", "0.1"), "add --model"),
        (
            (
                "drive",
                "--route",
                "tiny-00",
                "--model",
                "pi0",
                "--fusion",
                "gate",
                "--side-yield",
                "-1",
            ),
            "side_yield must be a number in [0, 2]",
        ),
        (
            ("eval", "--suite", "tiny-00", "--agent", "weak", "--model", "pi0", "--steer-only"),
            "modify an arbitration: add --fusion",
        ),
        (
            tuple(
                [
                    "eval",
                    "--suite",
                    "tiny-00",
                    "--agent",
                    "weak",
                    "--model",
                    "pi0",
                    "--fusion",
                    "gate",
                    "--agree-steer",
                    "3",
                ]
            ),
            "agree_steer must be a number in (0, 2]",
        ),
        (
            tuple(
                [
                    "rounds",
                    "--agent",
                    "weak",
                    "--supervisor",
                    "experienced",
                    "--rounds",
                    "1",
                    "--fusion",
                    "gate",
                    "--max-hold-s",
                    "-2",
                ]
            ),
            "max_hold_s must be in [0, 60]",
        ),
        (("train", "--db", "x.db", "--mode", "bayes", "--prior-scale", "-1"), "prior_scale"),
    ],
)
def test_bad_values_are_refused(args, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a relative --db that were opened lands here, and is seen
    _one_error(cli(capsys, *args, check=False), 2, needle)
    assert list(tmp_path.iterdir()) == []  # refused before anything was created


def test_explicit_route_ids_are_canonical(tmp_path, capsys):
    db = tmp_path / "c.db"
    cli(
        capsys,
        "collect",
        "--suite",
        "s007/tiny-00",
        "--agent",
        "expert",
        "--no-images",
        "--db",
        str(db),
    )
    import sqlite3

    assert sqlite3.connect(db).execute("select route from episodes").fetchall() == [("s7/tiny-00",)]


def test_workers_are_capped_and_it_is_said(tmp_path, capsys):
    p = cli(
        capsys, "collect", "--suite", "tiny-00", "--agent", "expert", "--no-images",
        "--db", str(tmp_path / "w.db"), "--workers", "999",
    )  # fmt: skip
    assert "--workers 999 capped to 1 (1 routes" in p.stderr


def test_reading_commands_never_create_a_database(tmp_path, capsys):
    missing = tmp_path / "nonexistent" / "dir" / "x.db"
    for args in (
        ("export", "--db", f"sqlite:///{missing}", "--out", str(tmp_path / "o")),
        ("drive", "--route", "tiny-00", "--agent", "learned", "--db", f"sqlite:///{missing}"),
        ("train", "--db", str(missing)),
    ):
        _one_error(cli(capsys, *args, check=False), 2, "does not exist")
    assert not (tmp_path / "nonexistent").exists()


def test_uri_form_creates_no_file_directory(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    p = cli(capsys, "export", "--db", "sqlite:///file:x.db?mode=ro&uri=true", "--out", "o",
            check=False)  # fmt: skip
    _one_error(p, 2, "does not exist")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.process
def test_a_read_only_database_in_collect_workers_is_one_message(tmp_path):
    db = tmp_path / "ro.db"
    run_cli("db", "upgrade", "--db", str(db))
    p = run_cli(  # two routes, two worker processes
        "collect", "--suite", "tiny-00,tiny-01", "--agent", "expert", "--no-images",
        "--db", f"sqlite:///file:{db}?mode=ro&uri=true", check=False,
    )  # fmt: skip
    _one_error(p, 1, "is read-only")
    assert [ln for ln in p.stderr.splitlines() if ln.startswith("hilobc: error")].__len__() == 1


def test_postgresql_passwords_never_appear(tmp_path, capsys):
    url = "postgresql://lab:s3cretpw@127.0.0.1:1/none"
    for args in (("export", "--db", url, "--out", str(tmp_path)), ("db", "revision", "--db", url)):
        p = cli(capsys, *args, check=False)
        assert p.returncode == 2 and "s3cretpw" not in p.stderr + p.stdout, p.stderr
        assert "Traceback" not in p.stderr


def test_a_plain_path_works_as_a_database(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cli(capsys, "collect", "--suite", "tiny-00", "--agent", "expert", "--no-images",
        "--db", "data/x.db")  # fmt: skip
    assert (tmp_path / "data" / "x.db").is_file()


@pytest.mark.usefixtures("pg_required")
def test_the_plain_postgresql_url_runs_collect_and_export(tmp_path, capsys):
    from sqlalchemy import make_url

    from tests.storage.conftest import _fresh_pg

    _fresh_pg()
    plain = make_url(PG_URL).set(drivername="postgresql").render_as_string(hide_password=False)
    cli(capsys, "collect", "--suite", "tiny-00", "--agent", "expert", "--db", plain)
    p = cli(capsys, "export", "--db", plain, "--out", str(tmp_path))
    assert "exported 1 episodes" in p.stdout


@pytest.mark.process
def test_piped_tables_are_not_cut_to_80_columns():
    p = subprocess.run(
        f"set -o pipefail; {sys.executable} -m hilobc routes | cat", shell=True,
        executable="/bin/bash", cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-1500:]
    rows = [ln for ln in p.stdout.splitlines() if "long-00" in ln]
    assert rows and "…" not in p.stdout and max(len(ln) for ln in p.stdout.splitlines()) > 80


@pytest.mark.process
def test_a_closed_pipe_is_not_a_traceback():
    p = subprocess.run(
        f"set -o pipefail; {sys.executable} -m hilobc routes --seed 3 --json | head -c 20",
        shell=True, executable="/bin/bash", cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert len(p.stdout) == 20 and "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr
    # 141 when the write met the closed pipe; 0 when all 13 kB were in the pipe before head left
    assert p.returncode in (0, 141), (p.returncode, p.stderr[-1500:])


def test_help_lists_choices_defaults_and_an_example(capsys):
    assert cli(capsys, "--version").stdout.startswith("hilobc ")
    h = cli(capsys, "collect", "--help").stdout
    for needle in ("weak", "experienced", "example:", "hilobc collect", "default: 2", "smoke ="):
        assert needle in h, needle
    assert "intervention frames" in cli(capsys, "eval", "--help").stdout  # what --budget means
    assert "parquet" in cli(capsys, "export", "--help").stdout


def test_models_command_lists_activates_and_rolls_back(tmp_path, capsys):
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
    rows = _json.loads(cli(capsys, "models", "--db", url, "--json").stdout)
    assert [(r["id"], r["status"]) for r in rows] == [(ids[0], "active"), (ids[1], "candidate")]
    assert "active" in cli(capsys, "models", "activate", str(ids[1]), "--db", url).stdout
    assert registry.active(e).id == ids[1]
    assert (
        f"version {ids[0]} is active again" in cli(capsys, "models", "rollback", "--db", url).stdout
    )
    _one_error(
        cli(capsys, "models", "activate", "42", "--db", url, check=False), 2, "no model version 42"
    )
    _one_error(
        cli(capsys, "models", "rollback", "--db", url, check=False), 2, "first one activated"
    )
    table = cli(capsys, "models", "--db", url).stdout
    assert "rejected" in table and "pi0" in table
    # The rolled-back version is rejected: serving it again must be asked for.
    _one_error(cli(capsys, "models", "activate", str(ids[1]), "--db", url, check=False), 2, "force")
    assert registry.active(e).id == ids[0]
    cli(capsys, "models", "activate", str(ids[1]), "--force", "--db", url)
    assert registry.active(e).id == ids[1]
