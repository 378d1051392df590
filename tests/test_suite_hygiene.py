"""The suite's own checks can fail: a test that leaves a file in the work tree fails the run; a
missing service skips locally and fails where required; interrupting pytest leaves no process
a test started behind."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.reaper import spawn

HERE = Path(__file__).resolve().parent

pytestmark = pytest.mark.process

LEAKY = """
from pathlib import Path

def test_writes_into_the_repository():
    Path(__file__).resolve().parents[1].joinpath("{name}").write_text("x")
"""


def _repo(tmp_path: Path, name: str) -> Path:
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "__init__.py").write_text("")
    for f in ("conftest.py", "reaper.py"):
        shutil.copy(HERE / f, tmp_path / "tests" / f)
    (tmp_path / "tests" / "test_leak.py").write_text(LEAKY.format(name=name))
    (tmp_path / ".gitignore").write_text("/*.db\n")
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    return tmp_path


@pytest.mark.parametrize("name", ["stray.txt", "x.db"])  # untracked, and ignored
def test_a_file_left_in_the_work_tree_fails_the_run(tmp_path, name):
    repo = _repo(tmp_path, name)
    p = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"],
        cwd=repo, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 1, p.stdout[-2000:]
    assert "1 passed" in p.stdout and "left files in the work tree" in p.stdout, p.stdout
    assert name in p.stdout.split("work tree")[-1]


NEEDS = """
from tests.conftest import need_browser, need_pg

def test_pg():
    need_pg()

def test_browser():
    need_browser()
"""


@pytest.mark.parametrize("required", [False, True])
def test_a_missing_service_skips_locally_and_fails_where_required(tmp_path, required):
    repo = _repo(tmp_path, "unused")
    (repo / "tests" / "test_leak.py").write_text(NEEDS)
    env = {k: v for k, v in os.environ.items() if not k.startswith("HILOBC_")}
    env["PATH"] = "/nonexistent"  # no chromium on it
    if required:
        env |= {"HILOBC_REQUIRE_PG": "1", "HILOBC_REQUIRE_BROWSER": "1"}
    p = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rsf", "-p", "no:cacheprovider", "tests"],
        cwd=repo, capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    if required:
        assert p.returncode == 1 and "2 failed" in p.stdout, p.stdout[-2000:]
        assert "HILOBC_REQUIRE_PG=1 requires it" in p.stdout, p.stdout[-2000:]
        assert "HILOBC_REQUIRE_BROWSER=1 requires it" in p.stdout, p.stdout[-2000:]
    else:
        assert p.returncode == 0 and "2 skipped" in p.stdout, p.stdout[-2000:]
        assert "no PostgreSQL server available" in p.stdout, p.stdout[-2000:]
        assert "chromium is not installed" in p.stdout, p.stdout[-2000:]


SERVES = """
import os, sys, time
from pathlib import Path
from tests.reaper import spawn

SERVER = "import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', " \\
         "'import time; time.sleep(600)']); time.sleep(600)"  # a server and its own child

def test_a_server_is_up_when_pytest_is_interrupted():
    p = spawn([sys.executable, "-c", SERVER])
    time.sleep(1.0)
    Path(os.environ["PGID_FILE"]).write_text(str(os.getpgid(p.pid)))
    time.sleep(600)
"""


def _group_gone(pgid: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_interrupting_pytest_leaves_no_server_behind(tmp_path, sig):
    repo = _repo(tmp_path, "unused")
    (repo / "tests" / "test_leak.py").write_text(SERVES)
    pgid_file = tmp_path / "pgid"
    env = {**os.environ, "PGID_FILE": str(pgid_file)}
    inner = spawn(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"],
        cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not pgid_file.exists() or not pgid_file.read_text():
        assert inner.poll() is None, inner.stdout.read()
        assert time.monotonic() < deadline, "the inner test never started its server"
        time.sleep(0.1)
    pgid = int(pgid_file.read_text())
    assert pgid != os.getpgid(inner.pid)  # the server runs in its own process group
    inner.send_signal(sig)
    out, _ = inner.communicate(timeout=60)
    assert _group_gone(pgid, 15), f"the server's group {pgid} outlived pytest: {out[-1500:]}"
    assert inner.returncode != 0
