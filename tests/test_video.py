"""Videos of drives (issue "open"): ``hilobc drive --video`` and ``hilobc replay --video`` write
H.264 MP4s whose decoded frames have the episode's count and the 768 x 544 layout, and whose HUD
band is the supervisor's colour on exactly the intervention frames (and the base agent's grey
elsewhere). Decoded with imageio-ffmpeg, independently of the writer's code."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest

pytestmark = pytest.mark.process
ROOT = Path(__file__).resolve().parents[1]
BAND = (150, 450)  # a pixel of the HUD's "who drives" band (row, column)


def _run(*args: str) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", "hilobc", *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    return p


def decode(path: Path) -> tuple[dict, list[np.ndarray]]:
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return meta, [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]


def who(frame: np.ndarray) -> str:
    r, g, b = (int(v) for v in frame[BAND])
    if abs(r - 255) < 30 and abs(g - 140) < 30 and b < 40:
        return "supervisor"
    if abs(r - 128) < 20 and abs(g - 128) < 20 and abs(b - 128) < 20:
        return "base"
    if r < 60 and abs(g - 120) < 35 and b > 190:
        return "mobc"
    return f"? {(r, g, b)}"


def test_drive_video_frames_and_the_supervisor_colour(tmp_path):
    out = tmp_path / "drive.mp4"
    p = _run("drive", "--route", "tiny-02", "--agent", "weak", "--supervisor", "experienced",
             "--json", "--video", str(out))  # fmt: skip
    res = json.loads(p.stdout)
    meta, frames = decode(out)
    assert meta["codec"] == "h264" and meta["size"] == (768, 544) and meta["fps"] == 15.0
    assert len(frames) == res["steps"]
    drivers = [who(f) for f in frames]
    assert set(drivers) <= {"base", "supervisor"}, set(drivers)
    iv = set(res["interventions"]["frame_list"])
    assert iv, "the supervisor must take over on this route for the check to mean anything"
    assert {i for i, d in enumerate(drivers) if d == "supervisor"} == iv


def test_replay_renders_a_recorded_episode(tmp_path):
    db = tmp_path / "rec.db"
    _run("collect", "--suite", "tiny-02", "--agent", "weak", "--supervisor", "experienced",
         "--db", f"sqlite:///{db}")  # fmt: skip
    con = sqlite3.connect(db)
    try:
        rows = con.execute('select "index", intervention from frames where episode_id = 1 '
                           'order by "index"').fetchall()  # fmt: skip
    finally:
        con.close()
    out = tmp_path / "replay.mp4"
    p = _run("replay", "--db", f"sqlite:///{db}", "--episode", "1", "--video", str(out))
    assert f"{len(rows)} frames" in p.stdout
    meta, frames = decode(out)
    assert meta["size"] == (768, 544) and len(frames) == len(rows)
    drivers = [who(f) for f in frames]
    want = ["supervisor" if iv != "none" else "base" for _, iv in rows]
    assert "supervisor" in want and drivers == want
    # The stored middle view is what the video shows top centre (JPEG in, H.264 out: close).
    from storage.images import decode_jpeg

    con = sqlite3.connect(db)
    try:
        jpg = con.execute('select img_middle from frames where episode_id = 1 and "index" = 40'
                          ).fetchone()[0]  # fmt: skip
    finally:
        con.close()
    stored = decode_jpeg(bytes(jpg))[..., ::-1].astype(float)  # BGR -> RGB
    shown = frames[40][:144, 256:512].astype(float)
    assert np.abs(stored - shown).mean() < 12.0


def test_replay_errors_are_one_line(tmp_path):
    db = tmp_path / "empty.db"
    _run("db", "upgrade", "--db", f"sqlite:///{db}")
    p = subprocess.run([sys.executable, "-m", "hilobc", "replay", "--db", f"sqlite:///{db}",
                        "--episode", "7", "--video", str(tmp_path / "x.mp4")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 2 and "no episode 7" in p.stderr and "Traceback" not in p.stderr


def test_drive_video_colours_the_frames_mobc_held(tmp_path):
    """Beside weak-opt under its manifest's steer-only gate (no supervisor), the band is MOBC's
    blue on exactly as many frames as the drive says MOBC held control (authority > 0.5)."""
    out = tmp_path / "mobc.mp4"
    p = _run("drive", "--route", "tiny-02", "--agent", "weak", "--model", "weak-opt", "--json",
             "--video", str(out))  # fmt: skip
    res = json.loads(p.stdout)
    _, frames = decode(out)
    drivers = [who(f) for f in frames]
    assert set(drivers) <= {"base", "mobc"}, set(drivers)
    held = round(res["mobc_share"] * res["steps"])
    assert held > 0, "MOBC must take control on this route for the check to mean anything"
    assert abs(drivers.count("mobc") - held) <= 1, (drivers.count("mobc"), held)


def test_render_video_writes_the_first_frames(tmp_path):
    out = tmp_path / "render.mp4"
    _run("render", "--route", "tiny-00", "--frames", "12", "--video", str(out))
    meta, frames = decode(out)
    assert meta["codec"] == "h264" and meta["size"] == (768, 544) and len(frames) == 12
    assert {who(f) for f in frames} == {"base"}
