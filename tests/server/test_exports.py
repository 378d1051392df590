"""The dataset export of the live server (issue "guard" 8): behind the token, one at a time,
in a child process, only the table and columns asked for, reused while the database has not
changed, and the loop keeps its rate while clients export."""

import io
import threading
import time

import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from tests.server.test_app import settings, wait_for
from workflow.exports import ExportBusy

pytestmark = pytest.mark.server
TOKEN = "export-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("exports")
    with TestClient(create_app(settings(tmp, api_token=TOKEN))) as c:
        wait_for(lambda: c.get("/api/session").json()["state"] == "running")
        wait_for(lambda: c.get("/api/session").json()["frame"] > 20)
        yield c


def pause(c: TestClient) -> None:
    assert c.post("/api/session/pause", headers=AUTH).status_code == 200
    wait_for(lambda: c.get("/api/session").json()["state"] == "paused")
    time.sleep(0.5)  # the recorder's last frames land


def resume(c: TestClient) -> None:
    assert c.post("/api/session/resume", headers=AUTH).status_code == 200


def test_the_export_needs_the_token(served):
    c = served
    assert c.get("/api/dataset/export").status_code == 401
    assert c.get("/api/dataset/export", headers={"Authorization": "Bearer no"}).status_code == 401
    r = c.get("/api/dataset/export?table=episodes", headers=AUTH)
    assert r.status_code == 200 and "mode" in pq.read_table(io.BytesIO(r.content)).column_names


def test_an_unchanged_database_is_exported_once_and_only_what_was_asked(served):
    c = served
    ex = c.app.state.exports
    pause(c)
    try:
        runs, hits = ex.runs, ex.hits
        a = c.get("/api/dataset/export", headers=AUTH)
        b = c.get("/api/dataset/export", headers=AUTH)
        assert a.status_code == b.status_code == 200 and a.content == b.content
        assert (ex.runs, ex.hits) == (runs + 1, hits + 1)  # the second is the first file
        full = pq.read_table(io.BytesIO(a.content))
        assert {"img_left", "img_middle", "img_right"} <= set(full.column_names)
        assert full.column("img_middle").null_count < full.num_rows  # the views are there
        slim = c.get("/api/dataset/export?images=false", headers=AUTH)
        t = pq.read_table(io.BytesIO(slim.content))
        assert not {"img_left", "img_middle", "img_right"} & set(t.column_names)
        assert t.num_rows == full.num_rows and len(slim.content) < len(a.content) / 3
        assert ex.runs == runs + 2
    finally:
        resume(c)
    f = c.get("/api/session").json()["frame"]
    wait_for(lambda: c.get("/api/session").json()["frame"] > f + 5)
    time.sleep(0.5)
    again = pq.read_table(io.BytesIO(c.get("/api/dataset/export", headers=AUTH).content))
    assert again.num_rows > full.num_rows and ex.runs == runs + 3  # new frames: a new export


def test_one_export_at_a_time(served):
    """While a frames export is written, another kind is refused (409) and the same kind
    waits and gets the same file; the one that ran was a child process."""
    c = served
    ex = c.app.state.exports
    got: dict = {}

    def first() -> None:
        got["a"] = c.get("/api/dataset/export", headers=AUTH)

    runs = ex.runs
    t = threading.Thread(target=first)
    t.start()
    wait_for(lambda: ex._running is not None, 10)
    other = c.get("/api/dataset/export?table=episodes&images=false", headers=AUTH)
    assert other.status_code == 409 and "being written" in other.json()["detail"]
    assert other.headers["retry-after"] == "10"
    same = c.get("/api/dataset/export", headers=AUTH)
    t.join(60)
    assert got["a"].status_code == same.status_code == 200
    assert same.content == got["a"].content and ex.runs == runs + 1
    from workflow.exports import ExportKey

    ex._running = ExportKey("frames", True)  # the service itself, not only the route
    try:
        with pytest.raises(ExportBusy, match="frames"):
            ex.get("episodes", False)
    finally:
        ex._running = None


def test_the_loop_keeps_its_rate_while_three_clients_export(served):
    c = served
    hz = c.app.state.live.settings.rate_hz
    lp = c.app.state.live.loop
    stop = threading.Event()
    codes: list[int] = []

    def client() -> None:
        while not stop.is_set():
            codes.append(c.get("/api/dataset/export", headers=AUTH).status_code)

    f0, t0 = lp.latest.get().tick, time.monotonic()
    threads = [threading.Thread(target=client) for _ in range(3)]
    for t in threads:
        t.start()
    time.sleep(8.0)
    stop.set()
    rate = (lp.latest.get().tick - f0) / (time.monotonic() - t0)
    for t in threads:
        t.join(60)
    assert codes and set(codes) <= {200, 409}, codes
    assert rate > 0.8 * hz, f"the loop ran at {rate:.1f} of {hz:g} Hz while clients exported"
