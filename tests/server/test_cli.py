"""The hilobc CLI: routes, drive, render, eval and its errors (in this process through
hilobc.cli.main; eval with worker processes as a real process)."""

import json
from pathlib import Path

import cv2
import pytest

from tests.server.helpers import cli
from tests.server.helpers import run_cli as _run


def test_routes_json_lists_64(capsys):
    rows = json.loads(cli(capsys, "routes", "--json").stdout)
    assert len(rows) == 64
    assert {"id", "group", "scenarios", "length_m", "condition", "instructions"} <= set(rows[0])


def test_routes_other_seed(capsys):
    rows = json.loads(cli(capsys, "routes", "--seed", "777", "--json").stdout)
    assert rows[0]["id"] == "s777/long-00" and len(rows) == 64


def test_drive_tiny_route_json_fields(capsys):
    out = json.loads(
        cli(capsys, "drive", "--route", "tiny-03", "--agent", "expert", "--json").stdout
    )
    for k in ("route", "agent", "ds", "rc", "is", "infractions", "steps", "duration_s"):
        assert k in out
    assert out["route"] == "tiny-03" and out["agent"] == "expert"
    assert isinstance(out["infractions"], list) and out["steps"] > 0
    # The expert drives tiny-03 clean: the whole route, no infraction, so DS = RC = 100.
    assert out["infractions"] == [] and out["rc"] == 100.0 and out["is"] == 1.0
    assert out["ds"] == 100.0


def test_unknown_route_and_agent_exit_2(capsys):
    p = cli(capsys, "drive", "--route", "tiny-42", check=False)
    assert p.returncode == 2 and "unknown route" in p.stderr
    p = cli(capsys, "drive", "--route", "tiny-01", "--agent", "nobody", check=False)
    assert p.returncode == 2 and "unknown agent" in p.stderr and "expert" in p.stderr
    p = cli(capsys, "render", "--route", "tiny-01", "--frames", "0", "--out", "/tmp/x", check=False)
    assert p.returncode == 2


def test_render_writes_pngs(tmp_path: Path, capsys):
    cli(capsys, "render", "--route", "tiny-00", "--frames", "3", "--out", str(tmp_path))
    files = sorted(tmp_path.glob("*.png"))
    assert len(files) == 12
    img = cv2.imread(str(files[0]))
    assert img is not None and img.std() > 5


@pytest.mark.process
def test_eval_smoke_json_groups_and_routes():
    out = json.loads(
        _run("eval", "--suite", "smoke", "--agent", "greedy", "--workers", "2", "--json").stdout
    )
    assert set(out["groups"]) == {"long", "short", "tiny"}
    for g in out["groups"].values():
        assert {"ds", "rc", "is"} <= set(g) and g["n"] == 2
    assert len(out["routes"]) == 6 and all("ds" in r for r in out["routes"])


def test_eval_bad_names_exit_2(capsys):
    p = cli(capsys, "eval", "--suite", "huge", "--agent", "weak", check=False)
    assert p.returncode == 2 and "unknown suite" in p.stderr
    p = cli(capsys, "eval", "--suite", "smoke", "--agent", "nobody", check=False)
    assert p.returncode == 2 and "unknown agent" in p.stderr
    p = cli(
        capsys, "eval", "--suite", "smoke", "--agent", "weak", "--supervisor", "sleepy", check=False
    )
    assert p.returncode == 2 and "unknown supervisor" in p.stderr
    p = cli(capsys, "eval", "--suite", "smoke", "--agent", "weak", "--workers", "0", check=False)
    assert p.returncode == 2


def test_drive_with_supervisor_reports_interventions(capsys):
    out = json.loads(
        cli(
            capsys,
            "drive",
            "--route",
            "tiny-02",
            "--agent",
            "weak",
            "--supervisor",
            "experienced",
            "--json",
        ).stdout
    )
    assert out["interventions"]["count"] >= 1 and out["interventions"]["frames"] > 0
