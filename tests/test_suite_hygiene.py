"""The suite's own checks can fail: a test that leaves a file in the work tree fails the run."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

pytestmark = pytest.mark.process

LEAKY = """
from pathlib import Path

def test_writes_into_the_repository():
    Path(__file__).resolve().parents[1].joinpath("{name}").write_text("x")
"""


def _repo(tmp_path: Path, name: str) -> Path:
    (tmp_path / "tests").mkdir()
    shutil.copy(HERE / "conftest.py", tmp_path / "tests" / "conftest.py")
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
    (repo / "tests" / "__init__.py").write_text("")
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
