"""``hilobc models register SPEC``: one resolver turns a path or a shipped name into a verified
registry record (``workflow.models``), registered once; a file that does not verify is refused
and nothing is registered."""

import json
import shutil

from tests.server.helpers import cli


def _rows(capsys, url: str) -> list[dict]:
    return json.loads(cli(capsys, "models", "--db", url, "--json").stdout)


def test_register_shipped_models_once_into_a_fresh_database(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'r.db'}"
    out = cli(capsys, "models", "register", "pi0", "--db", url).stdout
    assert "registered as model version 1 (active, role pi0)" in out
    assert "already registered as model version 1" in cli(capsys, "models", "register", "pi0",
                                                           "--db", url).stdout  # fmt: skip
    assert "model version 2 (candidate" in cli(capsys, "models", "register", "weak-opt",
                                               "--db", url).stdout  # fmt: skip
    rows = _rows(capsys, url)
    assert [(r["id"], r["status"], r["role"]) for r in rows] == [
        (1, "active", "pi0"), (2, "candidate", "candidate")]  # fmt: skip
    assert rows[1]["metrics"]["imported"] == "weak-opt" and len(rows[1]["sha256"]) == 64


def test_register_refuses_what_does_not_verify(tmp_path, capsys):
    from trainer.agent import resolve_model

    url = f"sqlite:///{tmp_path / 'r.db'}"
    bad = cli(capsys, "models", "register", "no-such-model", "--db", url, check=False)
    assert bad.returncode == 2 and "no such checkpoint" in bad.stderr and "pi0" in bad.stderr
    src = resolve_model("pi0").path
    copy = tmp_path / "tampered.safetensors"
    shutil.copy(src, copy)
    shutil.copy(src.replace(".safetensors", ".json"), tmp_path / "tampered.json")
    data = bytearray(copy.read_bytes())
    data[-100] ^= 0xFF  # one flipped byte in the weights: the manifest's sha256 no longer holds
    copy.write_bytes(bytes(data))
    bad = cli(capsys, "models", "register", str(copy), "--db", url, check=False)
    assert bad.returncode == 2 and "sha256" in bad.stderr.lower(), bad.stderr
    assert _rows(capsys, url) == []  # nothing registered
    ok = cli(capsys, "models", "register", src, "--db", url).stdout
    assert "model version 1 (active, role pi0)" in ok
