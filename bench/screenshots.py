"""Screenshots of the cockpit and of each dashboard tab, at 1920 x 1080 and 1366 x 768, in a
real browser against a real server (issue "cockpit" 10), with the layout measured.

Starts ``hilobc serve`` (weak + the shipped pi_0 on ``long-00``, the dashboard on), opens
``/cockpit`` and ``/dashboard/`` in headless chromium (Playwright), and for each size writes
``docs/img/cockpit-<w>x<h>.jpg`` and ``docs/img/dashboard-<tab>-<w>x<h>.jpg``. For the cockpit
it measures the views' rendered widths and whether the banner, the instruction and the pad
are on screen; it prints a table and writes ``results/screenshots.json``.

    python bench/screenshots.py [--out-dir docs/img]

Judge the pictures by eye: the numbers say only that the parts are where they should be.
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _serve  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]  # fmt: skip
SIZES = ((1920, 1080), (1366, 768))
ON_SCREEN = ("#banner", "#instruction", "#speed", "#m-t", "#m-p", "iframe[title=teleop]")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _inside(b: dict | None, w: int, h: int) -> bool:
    return b is not None and b["x"] >= 0 and b["y"] >= 0 and b["x"] + b["width"] <= w and (
        b["y"] + b["height"] <= h)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out-dir", default=str(ROOT / "docs" / "img"))
    ap.add_argument("--out", default=str(ROOT / "results" / "screenshots.json"))
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit("chromium is not installed (apt-get install -y chromium)")
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="shots-"))
    p, url = _serve.start(tmp / "s.db", "--route", "long-00", "--trainer", "off",
                          "--viser-port", str(_free_port()), ui=True)  # fmt: skip
    rows = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=ARGS)
            for w, h in SIZES:
                page = browser.new_page(viewport={"width": w, "height": h})
                page.goto(f"{url}/cockpit")
                page.wait_for_function("window.frames_shown >= 30", timeout=60000)
                time.sleep(1.0)
                widths = [page.locator(f"#v{i}").bounding_box()["width"] for i in range(3)]
                inside = {s: _inside(page.locator(s).bounding_box(), w, h) for s in ON_SCREEN}
                scroll = page.evaluate("document.scrollingElement.scrollHeight") > h
                shot = out_dir / f"cockpit-{w}x{h}.jpg"
                page.screenshot(path=str(shot), quality=80)
                rows.append({"page": "cockpit", "size": f"{w}x{h}", "file": shot.name,
                             "view_px": [round(x) for x in widths], "on_screen": inside,
                             "scrolls": scroll})  # fmt: skip
                page.close()
                page = browser.new_page(viewport={"width": w, "height": h})
                page.goto(f"{url}/dashboard/")
                page.wait_for_selector("[data-mode]", timeout=60000)
                page.wait_for_function("document.querySelectorAll('img').length >= 3",
                                       timeout=30000)  # fmt: skip
                for tab in ("Live", "Training", "Replay"):
                    page.get_by_role("tab", name=tab).click()
                    time.sleep(2.0)
                    shot = out_dir / f"dashboard-{tab.lower()}-{w}x{h}.jpg"
                    page.screenshot(path=str(shot), quality=80)
                    rows.append({"page": f"dashboard {tab}", "size": f"{w}x{h}",
                                 "file": shot.name})  # fmt: skip
                page.close()
            browser.close()
    finally:
        _serve.stop(p)
    print(f"{'page':<20} {'size':<10} {'views [px]':<16} {'all on screen':<14} file")
    for r in rows:
        v = "/".join(str(x) for x in r.get("view_px", [])) or "-"
        on = "-" if "on_screen" not in r else str(all(r["on_screen"].values()) and not r["scrolls"])
        print(f"{r['page']:<20} {r['size']:<10} {v:<16} {on:<14} {r['file']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"shots": rows, "url": url}, indent=2))


if __name__ == "__main__":
    main()
