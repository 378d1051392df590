"""Storage test fixtures: a migrated SQLite database per test (and PostgreSQL when available)."""

from __future__ import annotations

import os

import pytest

from storage.engine import make_engine
from storage.migrate import upgrade


def pg_url() -> str | None:
    return os.environ.get("HILOBC_TEST_PG_URL")


@pytest.fixture
def sqlite_url(tmp_path):
    return f"sqlite:///{tmp_path / 'test.db'}"


@pytest.fixture
def engine(sqlite_url):
    e = make_engine(sqlite_url)
    upgrade(e)
    yield e
    e.dispose()
