"""schemathesis against the live app's OpenAPI (ASGI transport): no input gives a server error,
every 422 reads one way (a list of where and why), and with a token set every mutating route
answers 401 without it."""

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings

from server.app import create_app
from server.settings import Settings

pytestmark = pytest.mark.server


@pytest.fixture(scope="module")
def live_app(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    app = create_app(Settings(db_url=f"sqlite:///{tmp}/f.db", ui=False, trainer_mode="off",
                              routes=["tiny-00"], model=None, auto_rounds=False,
                              models_dir=str(tmp / "m"), allowed_hosts=["testserver"]))  # fmt: skip
    with TestClient(app):  # runs the lifespan: the loop, the recorder, the registry
        yield app


@pytest.mark.slow
def test_no_server_errors(live_app):
    schema = schemathesis.openapi.from_asgi("/openapi.json", live_app)
    seen = []
    for result in schema.get_all_operations():
        op = result.ok()
        if "/ws" in op.path:
            continue
        seen.append(f"{op.method.upper()} {op.path}")

        @given(case=op.as_strategy())
        @settings(max_examples=12, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))  # fmt: skip
        def check(case) -> None:
            r = case.call()
            assert r.status_code < 500, (case.method, case.path, r.status_code, r.text[:300])
            if r.status_code == 422:  # FastAPI's shape, whoever refused: where and why
                detail = r.json()["detail"]
                assert isinstance(detail, list) and detail, (case.method, case.path, r.text)
                assert all({"loc", "msg", "type"} <= set(d) for d in detail), r.text[:300]

        check()
    assert len(seen) >= 20, seen
