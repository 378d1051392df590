"""A base agent together with MOBC through eq. 4, from the command line: drive, eval and
collect with --model (a path, 'active' or a version id), and what the frames record."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from tests.server.helpers import cli


@pytest.fixture(scope="module")
def registered(tmp_path_factory):
    """A database whose registry holds an active MOBC (a copy of the shipped pi_0: it ends its
    routes, where an untrained model drives to the time limit): enough to exercise eq. 4."""
    import shutil

    from storage import registry
    from storage.engine import write_transaction
    from storage.schema import open_database
    from trainer.agent import resolve_model

    d = tmp_path_factory.mktemp("reg")
    src = Path(resolve_model("pi0").path)
    for suffix in (".safetensors", ".json"):
        shutil.copy(src.with_suffix(suffix), d / f"m{suffix}")
    man = json.loads((d / "m.json").read_text())
    url = f"sqlite:///{d / 'r.db'}"
    e = open_database(url)
    vid = write_transaction(
        e,
        lambda s: registry.register_in(
            s, str(d / "m.safetensors"), man["sha256"], man["config"], role="pi0"
        ),
    )
    e.dispose()
    return url, d / "m.safetensors", vid


def test_drive_base_plus_mobc_reports_the_model_and_p_to(registered, capsys):
    url, path, vid = registered
    out = json.loads(
        cli(
            capsys, "drive", "--route", "tiny-00", "--agent", "weak", "--model", str(path), "--json"
        ).stdout
    )
    assert out["model"] == {
        "path": str(path),
        "version": None,
        "sha256": None,
        "arbitration": "eq4",
    }
    # The shipped pi_0 never saw a takeover (D_Init only): its P_to stays near 0.006 and never
    # passes 0.5. A broken P_to path (None, a constant 1, an uncalibrated head) fails here.
    assert 0.0 < out["p_to_mean"] < 0.05 and out["p_to_high"] == 0.0, out
    by_id = json.loads(
        cli(
            capsys,
            "drive",
            "--route",
            "tiny-00",
            "--agent",
            "weak",
            "--model",
            str(vid),
            "--db",
            url,
            "--json",
        ).stdout
    )
    assert by_id["model"]["version"] == vid and by_id["p_to_mean"] == pytest.approx(
        out["p_to_mean"]
    )
    alone = json.loads(
        cli(capsys, "drive", "--route", "tiny-00", "--agent", "weak", "--json").stdout
    )
    assert alone["model"] is None and alone["p_to_mean"] is None


@pytest.mark.slow  # two routes in worker processes, with MOBC
def test_eval_base_plus_active_model_names_it_per_group(registered, capsys):
    url, _, vid = registered
    out = json.loads(
        cli(capsys, "eval", "--suite", "tiny-00,short-00", "--agent", "weak", "--model", "active",
            "--db", url, "--workers", "2", "--json",
        ).stdout
    )  # fmt: skip
    assert out["model"]["version"] == vid and out["model"]["arbitration"] == "eq4"
    for g in ("tiny", "short"):
        grp = out["groups"][g]
        assert 0.0 < grp["p_to_mean"] < 0.05 and grp["p_to_high"] == 0.0, grp  # pi_0: see above


@pytest.mark.slow  # collect with a model: ~0.4 s a frame
def test_collect_records_the_version_and_p_to_on_every_frame(registered, capsys):
    url, _, vid = registered
    cli(capsys, "collect", "--suite", "tiny-01", "--agent", "weak", "--model", "active",
        "--supervisor", "experienced", "--db", url, "--no-images",
    )  # fmt: skip
    con = sqlite3.connect(url.removeprefix("sqlite:///"))
    ((ep, ep_version),) = con.execute("select id, model_version_id from episodes").fetchall()
    assert ep_version == vid
    rows = con.execute(
        "select model_version_id, p_to, a_base, a_exec, intervention from frames where episode_id = ?",
        (ep,),
    ).fetchall()
    assert rows and all(r[0] == vid and r[1] is not None for r in rows)
    # Without an intervention the executed action is eq. 4's blend, so it differs from a_base.
    plain = [r for r in rows if r[4] == "none"]
    assert any(json.loads(r[2]) != json.loads(r[3]) for r in plain)


def test_bad_model_references_are_refused(registered, capsys):
    url, _, _ = registered
    for args, needle in (
        (("--model", "99", "--db", url), "no model version 99"),
        (("--model", "active"), "add --db URL"),
        (("--model", "/nope/m.safetensors"), "no such checkpoint"),
    ):
        p = cli(capsys, "drive", "--route", "tiny-00", "--agent", "weak", *args, check=False)
        assert p.returncode == 2 and needle in p.stderr and "Traceback" not in p.stderr, p.stderr
