"""A real ``hilobc serve`` for the benchmarks: started on a free port, waited for, stopped."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def start(db: Path, *args: str, env: dict | None = None, timeout: float = 180.0, ui: bool = False):
    """``(process, url)`` of a server on ``db`` (no dashboard unless ``ui``) once its session
    runs; exits with the server's log if it does not come up."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    e = {**os.environ, "HILOBC_MODELS_DIR": str(db.parent / "models"),
         "HILOBC_AUTO_ROUNDS": "false", "HILOBC_ROUND_PREVALIDATE": "false",
         **(env or {})}  # fmt: skip
    log = db.parent / "serve.log"
    p = subprocess.Popen(
        [sys.executable, "-m", "hilobc", "serve", "--db", str(db), "--port", str(port),
         *([] if ui else ["--no-ui"]), *args],
        cwd=ROOT, env=e, stdout=open(log, "w"), stderr=subprocess.STDOUT,  # noqa: SIM115
    )  # fmt: skip
    t0 = time.monotonic()
    while True:
        try:
            if httpx.get(f"{url}/api/session", timeout=2).json()["state"] == "running":
                return p, url
        except (httpx.HTTPError, KeyError, ValueError):
            pass
        if p.poll() is not None or time.monotonic() - t0 > timeout:
            p.kill()
            sys.exit(f"the server did not start: {log.read_text()[-2000:]}")
        time.sleep(0.5)


def stop(p: subprocess.Popen) -> None:
    p.send_signal(signal.SIGINT)
    try:
        p.wait(60)
    except subprocess.TimeoutExpired:
        p.kill()
