"""The lab deployment's files (issue "deploy"): the Dockerfile passes hadolint and keeps its
promises (CPU torch before the rest, dependency layer before the code, non-root, healthcheck,
one ``hilobc serve``); docker-compose.yml resolves with ``.env.example`` and wires server +
trainer + PostgreSQL as the README says. No engine runs here: the image build itself is not
exercised (README, "Lab deployment"); tests/e2e/test_topology.py runs the same services as
processes."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from tests.conftest import need_compose

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "Dockerfile"


def hadolint(text: str, tmp_path: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("hadolint") or str(Path(__import__("sys").executable).parent / "hadolint")
    f = tmp_path / "Dockerfile"
    f.write_text(text)
    return subprocess.run([exe, "--no-color", str(f)], capture_output=True, text=True, timeout=60)


def compose_config(env_file: Path, tmp_path: Path) -> dict:
    """docker-compose's own resolution of the file (interpolation, anchors, defaults)."""
    out = subprocess.run(
        [need_compose(), "--project-directory", str(ROOT), "-f", str(ROOT / "docker-compose.yml"),
         "--env-file", str(env_file), "config"],
        capture_output=True, text=True, timeout=60, cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    return yaml.safe_load(out.stdout)


def test_dockerfile_passes_hadolint_and_a_broken_one_does_not(tmp_path):
    text = DOCKERFILE.read_text()
    ok = hadolint(text, tmp_path)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    # The linter is live: an untagged base image and a root user at the end are findings.
    bad = hadolint(text.replace("ARG BASE_IMAGE=python:3.11-slim-bookworm",
                                "ARG BASE_IMAGE=python") + "\nUSER root\n", tmp_path)  # fmt: skip
    assert bad.returncode != 0 and "DL3002" in bad.stdout, bad.stdout


def test_dockerfile_layers_and_runtime():
    lines = [x.strip() for x in DOCKERFILE.read_text().splitlines()]
    first = {k: next(i for i, x in enumerate(lines) if x.startswith(k)) for k in (
        "RUN pip install --index-url", "COPY pyproject.toml", "&& pip install -r",
        "COPY sim", "RUN pip install --no-deps .")}  # fmt: skip
    order = [first[k] for k in ("RUN pip install --index-url", "COPY pyproject.toml",
                                "&& pip install -r", "COPY sim", "RUN pip install --no-deps .")]  # fmt: skip
    assert order == sorted(order), first  # torch, then the dependencies, then the code
    assert "download.pytorch.org/whl/cpu" in DOCKERFILE.read_text()  # the CPU build by default
    assert sum(x.startswith("FROM ") for x in lines) == 2  # multi-stage
    user = [x for x in lines if x.startswith("USER ")]
    assert user and user[-1] not in ("USER root", "USER 0") and re.match(r"USER \d+", user[-1])
    assert any("PYTHONUNBUFFERED=1" in x for x in lines)
    hc = next(i for i, x in enumerate(lines) if x.startswith("HEALTHCHECK"))
    assert "/health" in lines[hc + 1]
    assert lines[-1] == 'CMD ["hilobc", "serve"]'
    ignored = (ROOT / ".dockerignore").read_text().split()
    for k in (".venv", "data", "results", "*.db", ".env", ".git"):
        assert k in ignored, k
    # Every package the project installs is copied into the image (a new layer once was not).
    import tomllib

    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"]["find"]["include"]  # fmt: skip
    packages = {x.rstrip("*") for x in include}
    assert packages == {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()} - {"tests"}
    for pkg in packages:
        assert f"COPY {pkg} ./{pkg}" in lines, pkg


def test_compose_resolves_and_wires_the_services(tmp_path):
    cfg = compose_config(ROOT / ".env.example", tmp_path)
    sv = cfg["services"]
    assert {"db", "migrate", "server", "trainer", "trainer-gpu"} <= set(sv)
    # The server and the trainer wait for a healthy database and for the one migration run.
    for name in ("server", "trainer", "trainer-gpu"):
        dep = sv[name]["depends_on"]
        assert dep["db"]["condition"] == "service_healthy", name
        assert dep["migrate"]["condition"] == "service_completed_successfully", name
    assert sv["migrate"]["command"] == ["hilobc", "db", "upgrade"]
    assert sv["migrate"]["depends_on"]["db"]["condition"] == "service_healthy"
    assert "pg_isready" in sv["db"]["healthcheck"]["test"]
    assert any(v.endswith(":/var/lib/postgresql/data:rw") or v.endswith(":/var/lib/postgresql/data")
               for v in map(str, sv["db"]["volumes"]))  # fmt: skip
    assert "pgdata" in cfg["volumes"]
    # One published port, on loopback by default: the API (the dashboard is behind it).
    ports = sv["server"]["ports"]
    assert len(ports) == 1, ports
    p = ports[0]
    assert (p["host_ip"], str(p["target"])) == ("127.0.0.1", "8000") if isinstance(p, dict) \
        else p.startswith("127.0.0.1:")  # fmt: skip
    assert "ports" not in sv["trainer"]
    # The trainer is the external one, on the same database and models volume as the server.
    env_s, env_t = sv["server"]["environment"], sv["trainer"]["environment"]
    assert env_s["HILOBC_TRAINER_MODE"] == "external"
    assert sv["trainer"]["command"][:2] == ["hilobc", "trainer"]
    assert env_s["HILOBC_DB_URL"] == env_t["HILOBC_DB_URL"]
    assert "@db:5432/" in env_s["HILOBC_DB_URL"]
    assert env_s["HILOBC_MODELS_DIR"] == env_t["HILOBC_MODELS_DIR"]
    assert sv["server"]["volumes"] == sv["trainer"]["volumes"]
    # The GPU trainer sits in its own profile with a device reservation.
    gpu = sv["trainer-gpu"]
    assert gpu.get("profiles") == ["gpu"]
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]


def enabled(services: dict, profiles: list[str]) -> set[str]:
    """Compose's rule: a service without ``profiles`` always starts, one with them only when
    one of its profiles is active."""
    return {n for n, s in services.items() if not s.get("profiles") or set(s["profiles"]) &
            set(profiles)}  # fmt: skip


def test_exactly_one_trainer_starts_under_each_profile(tmp_path):
    """``docker compose up`` with the example's COMPOSE_PROFILES starts the CPU trainer, and
    the gpu profile starts the GPU trainer instead of, not beside, it: two trainers would both
    claim rounds."""
    sv = compose_config(ROOT / ".env.example", tmp_path)["services"]
    example = dict(line.split("=", 1) for line in (ROOT / ".env.example").read_text().splitlines()
                   if line and not line.startswith("#"))  # fmt: skip
    default = example["COMPOSE_PROFILES"].split(",")
    assert enabled(sv, default) == {"db", "migrate", "server", "trainer"}
    assert enabled(sv, ["gpu"]) == {"db", "migrate", "server", "trainer-gpu"}


def test_compose_needs_the_secrets_and_commits_none(tmp_path):
    """Without an env file compose refuses (the token and password have no default), and the
    shipped example holds placeholders only; ``.env`` is ignored by git."""
    empty = tmp_path / "empty.env"
    empty.write_text("")
    out = subprocess.run(
        [need_compose(), "--project-directory", str(ROOT), "-f", str(ROOT / "docker-compose.yml"),
         "--env-file", str(empty), "config"],
        capture_output=True, text=True, timeout=60, cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode != 0 and "POSTGRES_PASSWORD" in out.stderr + out.stdout
    example = dict(
        line.split("=", 1) for line in (ROOT / ".env.example").read_text().splitlines()
        if line and not line.startswith("#")
    )  # fmt: skip
    assert example["HILOBC_API_TOKEN"].startswith("change-me")
    assert example["POSTGRES_PASSWORD"].startswith("change-me")
    ignored = subprocess.run(["git", "check-ignore", "-q", ".env"], cwd=ROOT)
    assert ignored.returncode == 0, ".env must be ignored by git"


@pytest.mark.parametrize("name", ["Dockerfile", "docker-compose.yml", ".env.example"])
def test_the_readme_documents_the_deployment(name):
    text = (ROOT / "README.md").read_text()
    assert "## Lab deployment" in text and name in text
