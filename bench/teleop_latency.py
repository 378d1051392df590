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
import shutil
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _serve  # noqa: E402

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
    p, url = _serve.start(tmp / "t.db", "--route", "long-00", "--trainer", "off")
    try:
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
        _serve.stop(p)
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
