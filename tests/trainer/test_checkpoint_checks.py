"""Checkpoints are checked before they are trusted: the manifest's config, tensor dtypes, and
the registry's recorded sha256; each refusal is one clear message (exit 2 from the CLI)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save

from tests.server.helpers import cli
from trainer.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from trainer.model import Mobc, MobcConfig


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("ck")
    torch.manual_seed(0)
    save_checkpoint(Mobc(MobcConfig()), d / "m")
    return d / "m.safetensors"


def _with_config(ckpt: Path, tmp_path: Path, **change: object) -> Path:
    out = tmp_path / "bad.safetensors"
    out.write_bytes(ckpt.read_bytes())
    man = json.loads(ckpt.with_suffix(".json").read_text())
    man["config"].update(change)
    out.with_suffix(".json").write_text(json.dumps(man))
    return out


@pytest.mark.parametrize(
    "change, reason",
    [
        ({"heads": 0}, "heads must be an integer in 1..64"),
        ({"d_model": -4}, "d_model must be an integer"),
        ({"image_hw": [72]}, "image_hw must be two integers"),
        ({"window": 10**9}, "window must be an integer in 1..64"),
        ({"layers": "4"}, "layers must be an integer"),
        ({"dropout": float("nan")}, "dropout"),
        ({"no_transformer": "yes"}, "no_transformer must be true or false"),
        ({"surprise": 1}, "unknown fields"),
        ({"d_model": 2048, "layers": 32}, "parameters, over the"),
    ],
)
def test_bad_configs_are_refused_before_anything_is_built(ckpt, tmp_path, change, reason):
    bad = _with_config(ckpt, tmp_path, **change)
    with pytest.raises(CheckpointError, match=reason):
        load_checkpoint(bad)


def test_a_tensor_of_the_wrong_dtype_is_refused(ckpt, tmp_path):
    model, man = load_checkpoint(ckpt)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    key = next(k for k, v in state.items() if v.is_floating_point())
    state[key] = state[key].to(torch.int64)
    blob = save(state)
    import hashlib

    out = tmp_path / "int.safetensors"
    out.write_bytes(blob)
    man["sha256"] = hashlib.sha256(blob).hexdigest()
    out.with_suffix(".json").write_text(json.dumps(man))
    with pytest.raises(CheckpointError, match=f"tensor {key} has dtype torch.int64"):
        load_checkpoint(out)


def test_the_registry_sha_is_compared(ckpt):
    load_checkpoint(
        ckpt, expected_sha256=json.loads(ckpt.with_suffix(".json").read_text())["sha256"]
    )
    with pytest.raises(CheckpointError, match="changed since it was registered"):
        load_checkpoint(ckpt, expected_sha256="0" * 64)


def test_a_manifest_cannot_ask_for_pretrained_downloads(ckpt, tmp_path):
    model, _ = load_checkpoint(_with_config(ckpt, tmp_path, pretrained=True))
    assert model.cfg.pretrained is False


def test_cli_refuses_a_bad_checkpoint_with_one_line(ckpt, tmp_path, capsys):
    bad = _with_config(ckpt, tmp_path, window=10**9)
    p = cli(
        capsys,
        "drive",
        "--route",
        "tiny-00",
        "--agent",
        "learned",
        "--model",
        str(bad),
        check=False,
    )
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.count("\n") == 1 and "window must be an integer" in p.stderr
    p = cli(
        capsys, "eval", "--suite", "tiny-00", "--agent", "learned", "--model", str(bad), check=False
    )
    assert p.returncode == 2 and "Traceback" not in p.stderr and "window" in p.stderr


def test_db_model_whose_file_changed_since_registration_is_refused(ckpt, tmp_path, capsys):
    """--agent learned --db: the file and its manifest were both replaced (so the manifest's
    own sha matches), but the registry's record does not."""
    from storage.engine import write_transaction
    from storage.models import ModelVersion
    from storage.schema import open_database

    path = tmp_path / "pi0.safetensors"
    man = save_checkpoint(Mobc(MobcConfig()), path)
    url = f"sqlite:///{tmp_path / 'r.db'}"
    engine = open_database(url)

    def reg(s):
        s.add(
            ModelVersion(
                checkpoint_path=str(path),
                sha256=man["sha256"],
                config={"role": "pi0"},
                status="active",
            )
        )

    write_transaction(engine, reg)
    ok = cli(
        capsys,
        "drive",
        "--route",
        "tiny-00",
        "--agent",
        "learned",
        "--db",
        url,
        "--json",
        check=False,
    )
    assert ok.returncode == 0, ok.stderr
    torch.manual_seed(1)
    save_checkpoint(Mobc(MobcConfig()), path)  # another model, self-consistent on disk
    p = cli(capsys, "drive", "--route", "tiny-00", "--agent", "learned", "--db", url, check=False)
    assert p.returncode == 2 and "changed since it was registered" in p.stderr, p.stderr
