"""Agent plugins (issue "open"): the example package in ``tests/plugins/wobbly`` is installed
with pip into a directory of the test's own (its dist-info carries the ``hilobc.agents`` entry
point), and put on ``PYTHONPATH``. Then its agent is listed with its description, drives a
route from the CLI, drives beside MOBC through eq. 4 in ``eval``, and is the live server's base
agent. Without the package on the path, the name is unknown and nothing is imported."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.process
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("plugin")
    src = tmp / "src"
    shutil.copytree(ROOT / "tests" / "plugins" / "wobbly", src)  # builds leave files beside it
    site = tmp / "site"
    p = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--target", str(site), str(src)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert list(site.glob("hilobc_wobbly-*.dist-info"))
    return site


def hilobc(*args: str, site: Path | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ}
    if site is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "hilobc", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def test_a_plugin_is_listed_and_drives_from_the_cli(plugin_path):
    listed = json.loads(hilobc("agents", "--json", site=plugin_path).stdout)
    by_name = {a["name"]: a for a in listed}
    assert by_name["wobbly"]["source"] == "hilobc-wobbly"
    assert by_name["wobbly"]["description"].startswith("Example plugin: follows the desired path")
    assert by_name["weak"]["source"] == "builtin" and by_name["learned"]["source"] == "hilobc-lab"
    p = hilobc("drive", "--route", "tiny-00", "--agent", "wobbly", "--json", site=plugin_path)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    assert got["agent"] == "wobbly" and got["rc"] > 50.0, got
    # Beside MOBC (eq. 4), scored by eval, in worker processes that find the plugin too.
    p = hilobc("eval", "--suite", "tiny-00,tiny-01", "--agent", "wobbly", "--model", "pi0",
               "--workers", "2", "--json", site=plugin_path)  # fmt: skip
    assert p.returncode == 0, p.stderr
    ev = json.loads(p.stdout)
    assert ev["agent"] == "wobbly" and [r["route"] for r in ev["routes"]] == ["tiny-00", "tiny-01"]
    assert ev["groups"]["tiny"]["p_to_mean"] is not None  # MOBC drove beside it


def test_without_the_package_the_name_is_unknown(tmp_path):
    p = hilobc("drive", "--route", "tiny-00", "--agent", "wobbly")
    assert p.returncode == 2 and "wobbly" in p.stderr and "Traceback" not in p.stderr
    # A module path is never imported from a typed name.
    p = hilobc("drive", "--route", "tiny-00", "--agent", "os:system")
    assert p.returncode == 2 and "Traceback" not in p.stderr


@pytest.mark.server
def test_a_plugin_is_the_live_servers_base_agent(plugin_path, tmp_path):
    from tests.e2e.test_serve import free_port, wait_for

    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(plugin_path), "HILOBC_MODELS_DIR": str(tmp_path)}
    log = open(tmp_path / "serve.log", "w")  # noqa: SIM115
    from tests.reaper import spawn

    proc = spawn([sys.executable, "-m", "hilobc", "serve", "--db", str(tmp_path / "l.db"),
                  "--port", str(port), "--no-ui", "--trainer", "off", "--agent", "wobbly",
                  "--route", "tiny-00"], cwd=ROOT, env=env, stdout=log,
                 stderr=subprocess.STDOUT)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:

        def running() -> bool:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()
            try:
                return httpx.get(f"{url}/api/session", timeout=2).json()["state"] == "running"
            except (httpx.HTTPError, KeyError, ValueError):
                return False

        wait_for(running, 120)
        s = httpx.get(f"{url}/api/session").json()
        assert s["agent"] == "wobbly"
        wait_for(lambda: httpx.get(f"{url}/api/session").json()["speed"] > 1.0, 30)
    finally:
        from tests.e2e.test_serve import stop

        stop(proc)
