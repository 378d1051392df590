"""The front page shows what the issues ask it to show, and nothing in it goes stale: the
example plugin it prints is the tested package's source, and every local link and image it
names exists."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_the_readme_prints_the_tested_example_plugin_verbatim():
    code = (ROOT / "tests" / "plugins" / "wobbly" / "hilobc_wobbly.py").read_text()
    assert "## Other people's policies" in README
    assert code in README, "README's plugin differs from tests/plugins/wobbly/hilobc_wobbly.py"
    assert len(code.splitlines()) <= 25


def test_every_local_link_and_image_in_the_readme_exists():
    targets = re.findall(r"\]\(([^)\s]+)\)", README)
    local = [t.split("#", 1)[0] for t in targets if "://" not in t and not t.startswith("#")]
    assert "docs/video_frame.jpg" in local, "the README shows a frame of a drive's video"
    missing = [t for t in local if t and not (ROOT / t).exists()]
    assert not missing, missing
