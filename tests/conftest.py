"""Suite-wide checks.

* **The work tree stays clean.** Every test writes under ``tmp_path``; a file the suite leaves
  in the repository (a relative ``--db x.db``, a ``data/`` database, an export) fails the run
  at the end, named in the report. Files that were already there are left out, and so are
  caches (``__pycache__``, ``.pytest_cache``, ``.ruff_cache``), the virtualenv and the
  benchmarks' ``results/``; edits to tracked files are not counted (someone may be editing
  while the suite runs).
* **Services that CI provides are required there.** The PostgreSQL variants need
  ``HILOBC_TEST_PG_URL`` and the browser tests need chromium; locally they skip and say why
  (:func:`need_pg`, :func:`need_browser`). ``.ci/run`` sets ``HILOBC_REQUIRE_PG=1`` and
  ``HILOBC_REQUIRE_BROWSER=1`` (``HILOBC_REQUIRE_COMPOSE=1`` for docker-compose,
  ``HILOBC_REQUIRE_RAY=1`` for the ray extra), which turn those skips into failures, so no
  lost coverage hides
  in CI as a skip.
* **No process outlives the session.** Servers and other long-lived processes start through
  :func:`tests.reaper.spawn` (their own process group); the reaper installed here stops what is
  left at the end, at exit, and when pytest gets SIGTERM or SIGINT.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from tests import reaper

ROOT = Path(__file__).resolve().parents[1]
# Hypothesis (under schemathesis, tests/server/test_fuzz.py) keeps a cache in ./.hypothesis:
# not in the work tree.
os.environ.setdefault(
    "HYPOTHESIS_STORAGE_DIRECTORY", str(Path(tempfile.gettempdir()) / "hilobc-hypothesis")
)
PG_URL = os.environ.get("HILOBC_TEST_PG_URL")
NO_PG = "no PostgreSQL server available: set HILOBC_TEST_PG_URL (.ci/run starts one via .ci/pg.sh)"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
NO_BROWSER = "chromium is not installed (.ci/run installs it)"
COMPOSE = shutil.which("docker-compose")
NO_COMPOSE = "docker-compose is not installed (.ci/run installs Debian's docker-compose)"


def _missing(reason: str, required_by: str) -> None:
    if os.environ.get(required_by) == "1":
        pytest.fail(f"{reason}; {required_by}=1 requires it (a skip here would hide coverage)",
                    pytrace=False)  # fmt: skip
    pytest.skip(reason)


def need_pg() -> str:
    """The PostgreSQL URL for a test; skips without one, fails with ``HILOBC_REQUIRE_PG=1``."""
    if not PG_URL:
        _missing(NO_PG, "HILOBC_REQUIRE_PG")
    return PG_URL  # type: ignore[return-value]


def pg_database(template: str | None = None) -> str:
    """A new database on the test server (the storage tests own the default one), empty or a
    copy of ``template`` (a URL from here, with no open connection: PostgreSQL's ``CREATE
    DATABASE ... TEMPLATE``); drop it with :func:`drop_pg_database`."""
    import uuid

    import psycopg
    from sqlalchemy.engine import make_url

    base = make_url(need_pg())
    name = f"hilobc_t_{uuid.uuid4().hex[:10]}"
    admin = base.set(drivername="postgresql").render_as_string(hide_password=False)
    copy = f' TEMPLATE "{make_url(template).database}"' if template else ""
    with psycopg.connect(admin, autocommit=True) as c:
        c.execute(f'CREATE DATABASE "{name}"{copy}')
    return base.set(database=name).render_as_string(hide_password=False)


def drop_pg_database(url: str) -> None:
    import psycopg
    from sqlalchemy.engine import make_url

    u = make_url(url)
    admin = u.set(drivername="postgresql", database="postgres")
    with psycopg.connect(admin.render_as_string(hide_password=False), autocommit=True) as c:
        c.execute(f'DROP DATABASE IF EXISTS "{u.database}" WITH (FORCE)')


def need_browser() -> str:
    """Chromium's path for a browser test; skips without it, fails with
    ``HILOBC_REQUIRE_BROWSER=1``."""
    if CHROMIUM is None:
        _missing(NO_BROWSER, "HILOBC_REQUIRE_BROWSER")
    return CHROMIUM  # type: ignore[return-value]


def need_compose() -> str:
    """docker-compose's path (it validates and resolves docker-compose.yml with no engine);
    skips without it, fails with ``HILOBC_REQUIRE_COMPOSE=1``."""
    if COMPOSE is None:
        _missing(NO_COMPOSE, "HILOBC_REQUIRE_COMPOSE")
    return COMPOSE  # type: ignore[return-value]


def need_ray():
    """The ``ray`` module (the optional extra, ``pip install '.[ray]'``); skips without it,
    fails with ``HILOBC_REQUIRE_RAY=1``."""
    try:
        import ray
    except ImportError:
        _missing("the ray extra is not installed (pip install '.[ray]'; .ci/run installs it)",
                 "HILOBC_REQUIRE_RAY")  # fmt: skip
    return ray


@pytest.fixture(scope="session")
def pg_required() -> str:
    """Session-scoped, so it runs before any module fixture that would start a server."""
    return need_pg()


@pytest.fixture(scope="session")
def browser_required() -> str:
    """Session-scoped, so it skips (or fails) before a module fixture starts a browser."""
    return need_browser()


_BEFORE = pytest.StashKey[set[str] | None]()
_EXCLUDE = (".venv", "**/__pycache__/**", ".pytest_cache", ".ruff_cache", "*.egg-info",
            "results")  # fmt: skip
"""Left out of the check: caches, the virtualenv, and ``results/`` (ignored; benchmarks write
there and may run beside the suite; no test does)."""


def new_files() -> set[str] | None:
    """Untracked and ignored files in the work tree (None outside a git checkout)."""
    try:
        p = subprocess.run(
            ["git", "status", "--porcelain", "--ignored", "--untracked-files=all", "--", "."]
            + [f":(exclude){x}" for x in _EXCLUDE],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return None
    if p.returncode != 0:
        return None
    return {ln[3:] for ln in p.stdout.splitlines() if ln[:2] in ("??", "!!")}


def pytest_sessionstart(session: pytest.Session) -> None:
    session.config.stash[_BEFORE] = new_files()
    reaper.install()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    left = reaper.reap()
    tr = session.config.pluginmanager.get_plugin("terminalreporter")
    if left and tr is not None:
        tr.write_line(f"reaper: stopped {len(left)} process group(s) a test left running: {left}")
    before = session.config.stash.get(_BEFORE, None)
    after = new_files()
    if before is None or after is None:
        return
    files = sorted(after - before)
    if files:
        msg = "the suite left files in the work tree (write under tmp_path): " + ", ".join(files)
        if tr is not None:
            tr.write_line("")
            tr.write_line(f"FAILED work tree: {msg}", red=True, bold=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
