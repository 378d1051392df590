"""hilobc train / pretrain on a database produced by hilobc collect."""

import json
import sqlite3
from pathlib import Path

import pytest

from tests.server.helpers import cli
from tests.server.helpers import run_cli as _run
from trainer.checkpoint import load_checkpoint


@pytest.fixture
def untrained_checkpoint(tmp_path) -> Path:
    """A randomly initialised MOBC checkpoint (enough to exercise the learned-agent plumbing)."""
    from trainer.checkpoint import save_checkpoint
    from trainer.model import Mobc, MobcConfig

    save_checkpoint(Mobc(MobcConfig()), tmp_path / "m")
    return tmp_path / "m"


@pytest.mark.slow
def test_pretrain_then_train_registers_models(tmp_path):
    db = tmp_path / "t.db"
    url = f"sqlite:///{db}"
    _run("collect", "--suite", "tiny-01,tiny-03,tiny-04", "--agent", "expert", "--db", url)
    _run(
        "collect",
        "--suite",
        "tiny-02,tiny-05",
        "--agent",
        "weak",
        "--supervisor",
        "experienced",
        "--db",
        url,
    )
    out = tmp_path / "models"
    # --max-frames keeps the oldest episodes that fit: here exactly the first two.
    con = sqlite3.connect(db)
    n12 = con.execute("select count(*) from frames where episode_id in (1, 2)").fetchone()[0]
    p = _run(
        "pretrain", "--db", url, "--epochs", "1", "--max-samples", "32", "--out", str(out),
        "--max-frames", str(n12 + 1), "--workers", "1",
    )  # fmt: skip
    assert "pi_0, active" in p.stdout
    # D_Init holds no intervention frame, so DA is undefined, and says so.
    assert "val DA n/a" in p.stdout
    pi0_path = con.execute("select checkpoint_path from model_versions").fetchone()[0]
    snap = load_checkpoint(pi0_path)[1]["dataset"]
    assert snap["episodes"] == [1, 2] and snap["set"] == "D_Init"
    p = _run(
        "train",
        "--db",
        url,
        "--init",
        "active",
        "--epochs",
        "1",
        "--max-samples",
        "32",
        "--out",
        str(out),
    )
    assert "candidate" in p.stdout and "val DA" in p.stdout
    con = sqlite3.connect(db)
    rows = con.execute(
        "select id, status, parent_id, checkpoint_path from model_versions order by id"
    ).fetchall()
    assert [r[1] for r in rows] == ["active", "candidate"] and rows[1][2] == rows[0][0]
    rounds = con.execute(
        "select status, model_version_id from training_rounds order by id"
    ).fetchall()
    assert rounds == [("finished", 1), ("finished", 2)]
    model, manifest = load_checkpoint(rows[1][3])
    hist = manifest["metrics"]["history"]
    assert {"loss", "l_act", "l_brk", "l_to", "val_da", "val_action_error"} <= set(hist[0])
    assert manifest["parent"] == 1
    json.dumps(manifest)
    assert Path(rows[1][3]).with_suffix(".json").exists()
    # The default --init is auto: it warm-starts from the active model (pi_0) when there is one.
    _run("train", "--db", url, "--epochs", "1", "--max-samples", "16", "--out", str(out))
    parent = con.execute("select parent_id from model_versions order by id desc").fetchone()[0]
    assert parent == rows[0][0]


def test_train_on_empty_database_fails_clearly(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'e.db'}"
    p = cli(capsys, "train", "--db", url, check=False)
    assert p.returncode == 2 and "empty" in p.stderr
    p = cli(capsys, "train", "--db", url, "--init", "active", check=False)
    assert p.returncode == 2


def test_learned_agent_needs_a_model(tmp_path, capsys):
    p = cli(capsys, "drive", "--route", "tiny-01", "--agent", "learned", check=False)
    assert p.returncode == 2 and "--model" in p.stderr
    p = cli(
        capsys,
        "drive",
        "--route",
        "tiny-01",
        "--agent",
        "learned",
        "--model",
        str(tmp_path / "none"),
        check=False,
    )
    assert p.returncode == 2 and "no such checkpoint" in p.stderr and "Traceback" not in p.stderr


def test_learned_agent_drives_from_a_checkpoint(untrained_checkpoint, capsys):
    out = json.loads(
        cli(
            capsys,
            "drive",
            "--route",
            "tiny-03",
            "--agent",
            "learned",
            "--model",
            str(untrained_checkpoint),
            "--json",
        ).stdout
    )
    assert out["agent"] == "learned" and out["steps"] > 0


@pytest.mark.slow  # an untrained model rarely ends the route: it drives to the time limit
def test_eval_learned_from_a_checkpoint(untrained_checkpoint, capsys):
    out = json.loads(
        cli(
            capsys,
            "eval",
            "--suite",
            "tiny-03",
            "--agent",
            "learned",
            "--model",
            str(untrained_checkpoint),
            "--json",
        ).stdout
    )
    assert out["routes"][0]["agent"] == "learned"


@pytest.mark.slow
def test_train_mode_bayes_gives_a_posterior_and_eval_reports_uncertainty(tmp_path):
    url = f"sqlite:///{tmp_path / 'b.db'}"
    _run("collect", "--suite", "tiny-01,tiny-03", "--agent", "expert", "--db", url)
    _run("collect", "--suite", "tiny-02,tiny-05,tiny-06", "--agent", "weak", "--supervisor",
         "experienced", "--db", url)  # fmt: skip
    out = tmp_path / "models"
    _run("pretrain", "--db", url, "--epochs", "1", "--max-samples", "32", "--out", str(out))
    p = _run("train", "--db", url, "--mode", "bayes", "--epochs", "1", "--max-samples", "300",
             "--out", str(out))  # fmt: skip
    assert "bayes:" in p.stdout and "adapted weights" in p.stdout
    man = json.loads((out / "mobc-round2.json").read_text())
    assert man["posterior"]["file"] == "mobc-round2.posterior.safetensors"
    assert man["metrics"]["bayes"]["mode"] == "bayes" and man["parent"] == 1
    model, _ = load_checkpoint(out / "mobc-round2")
    assert model.posterior_std and all((v > 0).all() for v in model.posterior_std.values())
    e = _run("eval", "--agent", "weak", "--model", "2", "--suite", "tiny-00", "--db", url, "--json")
    res = json.loads(e.stdout)
    assert res["groups"]["tiny"]["uncertainty_mean"] > 0
    # bayes needs a model to update
    empty = f"sqlite:///{tmp_path / 'e.db'}"
    _run("collect", "--suite", "tiny-02,tiny-05", "--agent", "weak", "--supervisor",
         "experienced", "--db", empty)  # fmt: skip
    bad = _run("train", "--db", empty, "--mode", "bayes", "--epochs", "1", check=False)
    assert bad.returncode == 2, bad.stderr  # a usage error, not a crash
    assert "--init active: the database has no active model (run hilobc pretrain)" in bad.stderr
    # ... and from the shipped pi_0, with no pretrain: --init names any model (registered first).
    p = _run("train", "--db", empty, "--mode", "bayes", "--init", "pi0", "--epochs", "1",
             "--max-samples", "300", "--out", str(tmp_path / "m2"))  # fmt: skip
    assert "bayes:" in p.stdout, p.stderr
    rows = json.loads(_run("models", "--db", empty, "--json").stdout)
    pi0, cand = rows[0], rows[1]
    assert pi0["role"] == "pi0" and pi0["metrics"]["imported"] == "pi0"
    assert cand["parent"] == pi0["id"] and cand["role"] == "candidate"
    assert load_checkpoint(cand["checkpoint"])[0].posterior_std
