"""Run `hilobc` as a real process (python -m server.cli) for the CLI tests."""

import subprocess
import sys


def run_cli(*args: str, check: bool = True, timeout: float = 900) -> subprocess.CompletedProcess:
    """Run the CLI with ``args``; with ``check``, assert exit 0 (showing stderr's tail)."""
    p = subprocess.run(
        [sys.executable, "-m", "server.cli", *args], capture_output=True, text=True, timeout=timeout
    )
    if check:
        assert p.returncode == 0, p.stderr[-2000:]
    return p
