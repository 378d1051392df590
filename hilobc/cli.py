"""The ``hilobc`` command line: the parser and the entry point (``hilobc``, ``python -m hilobc``).

Commands, one module per group: ``agents``, ``routes``, ``drive``, ``replay``, ``render``,
``eval`` (:mod:`hilobc.drive`); ``db``, ``collect``, ``export`` (:mod:`hilobc.data`);
``pretrain``, ``train``, ``rounds``, ``models`` (:mod:`hilobc.training`); ``serve``,
``trainer``, ``demo`` (:mod:`hilobc.serve`). Commands parse, call a service of the workflow
layer, and print.

Exit codes: 0 success; 1 a job failed at run time (one clear line, e.g. a read-only database);
2 bad input (an unknown route, agent, checkpoint or argument); 130 / 143 stopped by SIGINT /
SIGTERM (episodes in progress are marked aborted, committed frames kept; sim/jobs.py);
141 the output pipe was closed (``| head``).
"""

from __future__ import annotations

import argparse
import os
import sys

from hilobc import data, drive, serve, training
from hilobc.common import EXIT_RUNTIME, CliError, HelpFormatter, fail


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("hilobc-lab")
    except PackageNotFoundError:
        ver = "unknown (not installed)"
    p = argparse.ArgumentParser(
        prog="hilobc",
        description="HiL-OBC Lab: human-in-the-loop online behaviour cloning",
        epilog="Ctrl-C or SIGTERM stops any command cleanly (exit 130 / 143): episodes in "
        "progress are marked aborted and every committed frame is kept.",
    )
    p.add_argument("--version", action="version", version=f"hilobc {ver}")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    def cmd(name: str, helptext: str, example: str) -> argparse.ArgumentParser:
        return sub.add_parser(
            name,
            help=helptext,
            description=helptext,
            epilog=f"example:\n  {example}",
            formatter_class=HelpFormatter,
        )

    for group in (drive, data, training, serve):
        group.add_commands(cmd)
    return p


def main(argv: list[str] | None = None) -> None:
    from sim.jobs import JobError, JobStopped, install_stop_handlers

    install_stop_handlers()
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        try:
            code = args.func(args)
        except KeyError as e:
            code = fail(str(e.args[0]))
        except JobError as e:
            code = fail(str(e), EXIT_RUNTIME)
        except CliError as e:
            code = fail(str(e))
        sys.stdout.flush()
    except JobStopped as e:
        print(
            f"hilobc: {e} (exit {e.exit_code}); any episode being recorded was marked aborted, "
            "its committed frames are kept",
            file=sys.stderr,
        )
        code = e.exit_code
    except BrokenPipeError:
        # The reader (| head) went away: no traceback; stdout is pointed at /dev/null so the
        # interpreter's final flush does not fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        code = 141
    raise SystemExit(code)


if __name__ == "__main__":
    main()
