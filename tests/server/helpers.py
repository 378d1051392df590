"""Run `hilobc` for the CLI tests: in this process (:func:`cli`, through ``hilobc.cli.main``
with capsys; the fast tier) or as a real process (:func:`run_cli`, python -m hilobc: exit
codes, pipes, signals and worker processes)."""

import os
import signal
import subprocess
import sys

import pytest

from tests.reaper import spawn


def run_cli(*args: str, check: bool = True, timeout: float = 900) -> subprocess.CompletedProcess:
    """Run the CLI with ``args``; with ``check``, assert exit 0 (showing stderr's tail). In its
    own process group, which the session's reaper stops if pytest is interrupted meanwhile."""
    cmd = [sys.executable, "-m", "hilobc", *args]
    proc = spawn(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    p = subprocess.CompletedProcess(cmd, proc.returncode, out, err)
    if check:
        assert p.returncode == 0, p.stderr[-2000:]
    return p


def cli(
    capsys: pytest.CaptureFixture, *args: str, check: bool = True
) -> subprocess.CompletedProcess:
    """``hilobc args`` in this process: ``hilobc.cli.main`` with stdout and stderr captured by
    ``capsys``; the exit code is the ``SystemExit`` it raises. What the command changes in the
    process (signal handlers, torch's thread count) is put back."""
    import torch

    from hilobc.cli import main

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    threads = torch.get_num_threads()
    capsys.readouterr()  # what came before is not this command's
    try:
        main(list(args))
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        torch.set_num_threads(threads)
    out, err = capsys.readouterr()
    p = subprocess.CompletedProcess(["hilobc", *args], code, out, err)
    if check:
        assert p.returncode == 0, p.stderr[-2000:]
    return p
