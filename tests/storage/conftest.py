"""Storage test fixtures: a fresh, migrated database per test, on SQLite and on PostgreSQL.

PostgreSQL tests run against a real server whose URL is in ``HILOBC_TEST_PG_URL`` (``.ci/run``
starts one on loopback with ``.ci/pg.sh``). Without it they are skipped, and the skip reason
says so in the test output; with ``HILOBC_REQUIRE_PG=1`` (``.ci/run``) they fail instead
(:func:`tests.conftest.need_pg`).
"""

from __future__ import annotations

import pytest
from sqlalchemy import text

from storage.engine import make_engine
from storage.migrate import upgrade
from storage.models import Base
from tests.conftest import NO_PG, PG_URL, need_pg

__all__ = ["NO_PG", "PG_URL", "need_pg"]


def _fresh_pg() -> str:
    e = make_engine(PG_URL)
    with e.begin() as c:
        Base.metadata.drop_all(c)
        c.execute(text("DROP TABLE IF EXISTS alembic_version"))
    e.dispose()
    return PG_URL  # type: ignore[return-value]


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "postgresql":
        need_pg()
        return _fresh_pg()
    return f"sqlite:///{tmp_path / 'test.db'}"


@pytest.fixture
def sqlite_url(tmp_path):
    return f"sqlite:///{tmp_path / 'test.db'}"


@pytest.fixture
def engine(url):
    e = make_engine(url)
    upgrade(e)
    yield e
    e.dispose()
