"""The live server applies the retention setting (issue "guard" 11) on its own thread and
reports the last pass in /health; the loop is not held up by it."""

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.app import create_app
from storage.models import Episode, Frame
from tests.server.test_app import settings, wait_for

pytestmark = pytest.mark.server


def test_the_server_prunes_ended_episodes_and_reports_it(tmp_path):
    st = settings(tmp_path, retention_hours=0.0, retention_interval_s=1.0, model=None)
    with TestClient(create_app(st)) as c:
        lv = c.app.state.live

        def ended() -> int:
            with lv.engine.connect() as conn:
                return conn.scalar(select(func.count()).where(Episode.status != "running"))

        wait_for(ended, 90)  # a tiny route ends (or the first episode is closed)
        wait_for(lambda: (c.get("/health").json()["retention"]["last"] or {}).get("frames"), 30)
        h = c.get("/health").json()
        assert h["retention"]["keep_hours"] == 0.0 and h["retention"]["last"]["error"] is None
        with lv.engine.connect() as conn:
            gone = conn.scalar(select(func.count()).where(Frame.img_left.is_(None)))
        assert gone > 0
        assert c.get("/api/session").json()["state"] == "running"
    off = settings(tmp_path / "off", model=None)
    with TestClient(create_app(off)) as c:
        assert c.get("/health").json()["retention"] is None
