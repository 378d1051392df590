"""Distributed training (issue "deploy"): ``hilobc pretrain --distributed`` under torchrun with
2 CPU processes (gloo) against the same command in one process with 2 micro-batches, on the
same database and seed, on SQLite and on PostgreSQL (the lab's shared store). The two take the same steps: the per-epoch training losses agree to
1e-4 (DDP averages the ranks' gradients; each rank takes half of every batch, BatchNorm and
dropout see the same samples and masks). Rank 0 alone writes and registers one checkpoint,
which loads and verifies, and holds the weights of the one-process run. The validation figures
are not compared: BatchNorm's running statistics follow rank 0's half of each batch (DDP
broadcasts rank 0's buffers; SyncBatchNorm needs a GPU)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.conftest import drop_pg_database, pg_database
from trainer.checkpoint import load_checkpoint

pytestmark = [pytest.mark.process, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
TRAIN = ["pretrain", "--epochs", "2", "--max-samples", "64", "--threads", "1"]


def _run(argv: list[str], **kw) -> subprocess.CompletedProcess:
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600, **kw)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    return p


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def d_init(request, tmp_path_factory) -> str:
    """The URL of a database holding D_Init (the expert on three tiny routes)."""
    if request.param == "postgresql":
        url = pg_database()
        request.addfinalizer(lambda: drop_pg_database(url))
    else:
        url = f"sqlite:///{tmp_path_factory.mktemp('ddp') / 'd_init.db'}"
    _run([sys.executable, "-m", "hilobc", "collect", "--suite", "tiny-01,tiny-03,tiny-04",
          "--agent", "expert", "--db", url])  # fmt: skip
    return url


def _copy(url: str, to: Path) -> str:
    """A copy of the database at ``url``: a file copy, or a PostgreSQL template copy."""
    if url.startswith("sqlite:///"):
        shutil.copyfile(url.removeprefix("sqlite:///"), to)
        return f"sqlite:///{to}"
    copy = pg_database(template=url)
    _COPIES.append(copy)
    return copy


_COPIES: list[str] = []


@pytest.fixture(autouse=True)
def _drop_copies():
    yield
    while _COPIES:
        drop_pg_database(_COPIES.pop())


def _rows(url: str, sql: str, **params) -> list[tuple]:
    from sqlalchemy import text

    from storage.schema import open_database

    engine = open_database(url, create=False)
    try:
        with engine.connect() as con:
            return [tuple(r) for r in con.execute(text(sql), params).all()]
    finally:
        engine.dispose()


def _history(url: str) -> tuple[list[dict], dict, torch.nn.Module]:
    rows = _rows(url, "select checkpoint_path, sha256 from model_versions")
    rounds = _rows(url, "select status from training_rounds")
    assert len(rows) == 1 and rounds == [("finished",)], (rows, rounds)
    model, manifest = load_checkpoint(rows[0][0], expected_sha256=rows[0][1])
    assert model.cfg is not None
    return manifest["metrics"]["history"], manifest["metrics"], model


def test_two_ranks_take_the_steps_of_one_process(d_init, tmp_path):
    one, two = _copy(d_init, tmp_path / "one.db"), _copy(d_init, tmp_path / "two.db")
    _run([sys.executable, "-m", "hilobc", *TRAIN, "--micro-batches", "2",
          "--db", one, "--out", str(tmp_path / "m1")])  # fmt: skip
    p = _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
              "2", "-m", "hilobc", *TRAIN, "--distributed", "--db", two,
              "--out", str(tmp_path / "m2")])  # fmt: skip
    assert p.stdout.count("round 1: model version 1") == 1  # rank 0 reports; rank 1 is silent
    h1, m1, model1 = _history(one)
    h2, m2, model2 = _history(two)
    assert m1["ranks"] == 1 and m2["ranks"] == 2
    assert len(list((tmp_path / "m2").glob("*.safetensors"))) == 1  # rank 0 alone wrote
    assert len(h1) == len(h2) == 2
    for a, b in zip(h1, h2, strict=True):
        for k in ("loss", "l_act", "l_brk", "l_to"):
            assert b[k] == pytest.approx(a[k], rel=1e-4, abs=1e-6), (k, a, b)
    # The same steps end in the same weights. The validation figures are not compared: they
    # read BatchNorm's running statistics, which follow rank 0's half of each batch under DDP
    # and both micro-batches in one process (after 2 epochs on 64 samples they move the action
    # error by up to ~15 %, depending on which episodes the split holds out).
    p1, p2 = dict(model1.named_parameters()), dict(model2.named_parameters())
    assert p1.keys() == p2.keys()
    for k, v in p1.items():
        assert torch.allclose(v, p2[k], rtol=1e-3, atol=1e-5), (k, (v - p2[k]).abs().max())
    buffers = [k for k, _ in model1.named_buffers() if k.endswith("running_mean")]
    assert buffers  # what the note above is about exists
    # The run learned: the second epoch's loss is below the first's.
    assert h2[1]["loss"] < h2[0]["loss"]


def test_distributed_outside_torchrun_is_one_clear_error(tmp_path):
    p = subprocess.run([sys.executable, "-m", "hilobc", "train", "--distributed",
                        "--db", f"sqlite:///{tmp_path / 'x.db'}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 2 and "torchrun" in p.stderr and "Traceback" not in p.stderr


def test_a_distributed_trainer_runs_a_queued_round(d_init, tmp_path):
    """``hilobc trainer --distributed`` under torchrun with 2 ranks: rank 0 claims the round the
    live server queued, both ranks train it, rank 0 validates, records and registers."""
    from storage.schema import open_database
    from workflow.round_queue import queue_round

    url = _copy(d_init, tmp_path / "live.db")
    cli = [sys.executable, "-m", "hilobc"]
    _run([*cli, "pretrain", "--epochs", "1", "--max-samples", "32", "--threads", "1",
          "--db", url, "--out", str(tmp_path / "pi0")])  # fmt: skip
    _run([*cli, "collect", "--suite", "tiny-02,tiny-05", "--agent", "weak", "--supervisor",
          "experienced", "--db", url])  # fmt: skip
    engine = open_database(url)
    rid = queue_round(engine, "request", {"agent": "weak", "scale": "ci",
                                          "models_dir": str(tmp_path / "models")})  # fmt: skip
    engine.dispose()
    p = _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
              "2", "-m", "hilobc", "trainer", "--distributed", "--once", "--db", url])  # fmt: skip
    assert "with 2 ranks" in p.stderr
    ((status, error, metrics),) = _rows(
        url, "select status, error, metrics from training_rounds where id = :rid", rid=rid
    )
    versions = _rows(url, "select id, checkpoint_path from model_versions order by id")
    assert status == "finished", error
    summary = (json.loads(metrics) if isinstance(metrics, str) else metrics)["summary"]
    assert summary["parent"] == 1 and summary["candidate"] == 2 and len(versions) == 2
    _, manifest = load_checkpoint(versions[1][1])
    assert manifest["metrics"]["ranks"] == 2
    assert len(list((tmp_path / "models").glob("*.safetensors"))) == 1
