"""Key-to-actuation latency of the teleop page, in a real browser, on loopback.

Starts the real server (``hilobc serve``, no dashboard, weak + the shipped pi_0 on ``long-00``,
every frame recorded), opens ``/teleop`` in headless chromium (Playwright), takes over, and
then, ``--presses`` times, fires a key in the page (alternately W and S) and waits until the
server's state message reports that input applied to a frame. Latency = from the keydown
handler in the page to the page receiving that frame's state: key -> WebSocket -> loop tick ->
frame -> push back, an upper bound on key-to-actuation (it includes the wait for the next
15 Hz tick, 0-67 ms).

    python bench/teleop_latency.py [--presses 100]

Goal (issue "webui"): p95 <= 100 ms. Writes ``results/teleop_latency.json``, prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]  # fmt: skip
MEASURE = """async (n) => {
  const pad = document.getElementById('pad');
  pad.click();
  const out = [];
  for (let i = 0; i < n; i++) {
    const code = i % 2 ? 'KeyS' : 'KeyW';
    const t0 = performance.now();
    pad.dispatchEvent(new KeyboardEvent('keydown', {code: code, bubbles: true}));
    const want = seq;
    while ((window.appliedSeq || 0) < want) await new Promise(r => setTimeout(r, 1));
    out.push(window.appliedAt - t0);
    window.dispatchEvent(new KeyboardEvent('keyup', {code: code, bubbles: true}));
    await new Promise(r => setTimeout(r, 120 + Math.random() * 60));
  }
  return out;
}"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presses", type=int, default=100)
    ap.add_argument("--out", default=str(ROOT / "results" / "teleop_latency.json"))
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit("chromium is not installed (apt-get install -y chromium)")
    tmp = Path(tempfile.mkdtemp(prefix="teleop-"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "HILOBC_MODELS_DIR": str(tmp / "models"), "HILOBC_AUTO_ROUNDS": "false"}
    p = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--db", str(tmp / "t.db"), "--port", str(port),
         "--no-ui", "--route", "long-00", "--trainer", "off"],
        cwd=ROOT, env=env, stdout=open(tmp / "serve.log", "w"), stderr=subprocess.STDOUT,  # noqa: SIM115
    )  # fmt: skip
    try:
        t0 = time.monotonic()
        while True:
            try:
                if httpx.get(f"{url}/api/session", timeout=2).json()["state"] == "running":
                    break
            except (httpx.HTTPError, KeyError, ValueError):
                pass
            if p.poll() is not None or time.monotonic() - t0 > 120:
                sys.exit(f"the server did not start: {(tmp / 'serve.log').read_text()[-2000:]}")
            time.sleep(0.5)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=ARGS)
            page = browser.new_page()
            page.goto(f"{url}/teleop")
            page.wait_for_function("window.appliedAt !== undefined", timeout=30000)
            page.click("#pad")
            page.keyboard.press("t")
            t0 = time.monotonic()
            while httpx.get(f"{url}/api/session").json()["mode"] != "manual":
                if time.monotonic() - t0 > 10:
                    sys.exit("the takeover did not land")
                time.sleep(0.05)
            lat = page.evaluate(MEASURE, args.presses)
            browser.close()
        st = httpx.get(f"{url}/api/session/stats").json()
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(60)
        except subprocess.TimeoutExpired:
            p.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    a = np.asarray(lat)
    res = {"presses": len(lat), "p50_ms": round(float(np.percentile(a, 50)), 1),
           "p95_ms": round(float(np.percentile(a, 95)), 1), "max_ms": round(float(a.max()), 1),
           "goal_p95_ms": 100, "met": bool(np.percentile(a, 95) <= 100),
           "deadman_stops": st["deadman_stops"], "overruns": st["overruns"]}  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(
        "| presses | key -> applied frame p50 / p95 / max [ms] | goal p95 | met |\n"
        "| --- | --- | --- | --- |\n"
        f"| {res['presses']} | {res['p50_ms']} / {res['p95_ms']} / {res['max_ms']} | 100 | "
        f"{'yes' if res['met'] else 'no'} |"
    )


if __name__ == "__main__":
    main()
