"""What every ``hilobc`` command shares: exit codes, argparse types and option groups, the
help texts, the database opener and the agent / supervisor / gate / fusion specs built from
the options."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable

from sim.agents import registered_agents
from sim.hil.supervisors import PROFILES

EXIT_USAGE = 2
"""Bad input: an unknown route, agent, checkpoint or argument (one line on stderr)."""
EXIT_RUNTIME = 1
"""A job failed at run time, e.g. a read-only database (one line on stderr)."""
MAX_SEED = 2**31 - 1
"""Seeds are stored in 32-bit integer columns (PostgreSQL ``integer``)."""


def fail(msg: str, code: int = EXIT_USAGE) -> int:
    print(f"hilobc: error: {msg}", file=sys.stderr)
    return code


def console():
    """A rich console; into a pipe or file it does not cut lines to 80 columns."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=1000, no_color=True)


def seed_type(v: str) -> int:
    """An argparse type: a seed in 0..2^31-1."""
    try:
        n = int(v)
    except ValueError:
        n = -1
    if not 0 <= n <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"expected a seed in 0..{MAX_SEED}, got {v!r}")
    return n


def nonempty(what: str):
    def parse(v: str) -> str:
        if not v.strip():
            raise argparse.ArgumentTypeError(f"{what} must not be empty")
        return v

    return parse


def int_at_least(minimum: int, what: str):
    """An argparse type: an integer >= ``minimum``."""

    def parse(v: str) -> int:
        try:
            n = int(v)
        except ValueError:
            n = minimum - 1
        if n < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {v!r}")
        return n

    return parse


positive_int = int_at_least(1, "a positive integer")
nonneg_int = int_at_least(0, "a non-negative integer")


def agent_spec(args: argparse.Namespace) -> tuple[str, dict, tuple[str, dict] | None]:
    """The agent name, its kwargs, and the learned policy that drives beside it (eq. 4).

    * ``--agent A --model M``: base agent A together with MOBC M through eq. 4;
    * ``--agent learned --model M`` (or ``--db URL`` alone: its active model): MOBC alone;
    * M is a checkpoint path, ``active`` or a version id (with ``--db``).

    The checkpoint is verified here, in the command's process (against the registry's sha256
    when it comes from ``--db``), so a bad one is one message and exit 2, never a traceback in
    a worker, and ``--model`` is never silently ignored."""
    from trainer.agent import resolve_model
    from trainer.checkpoint import CheckpointError, load_checkpoint

    spec = getattr(args, "model", None)
    db = getattr(args, "db", None)
    if spec is None and args.agent != "learned":
        return args.agent, {}, None
    if spec is None:
        spec = "active" if db else None
        if spec is None:
            raise CliError(
                "the learned agent needs --model PATH or --db URL (whose active model it loads)"
            )
    try:
        ref = resolve_model(spec, db)
    except (*db_errors(), KeyError) as e:
        raise CliError(str(e.args[0]) if isinstance(e, KeyError) else str(e)) from None
    try:
        _, manifest = load_checkpoint(ref.path, expected_sha256=ref.sha256)
    except CheckpointError as e:
        raise CliError(str(e)) from None
    args.model_manifest = manifest  # verified once; the options that depend on it read it here
    kw = {"model": ref.path, "sha256": ref.sha256, "version": ref.version}
    if args.agent == "learned":
        return "learned", kw, None
    return (
        args.agent,
        {},
        ("mobc", {"path": ref.path, "sha256": ref.sha256, "version": ref.version}),
    )


def model_json(kw: dict, policy: tuple[str, dict] | None, fusion: str | None = None) -> dict | None:
    """What the JSON of drive/eval says about the model that drove (None without one);
    ``fusion`` is the arbitration that ran (``EpisodeResult.fusion``)."""
    src = policy[1] if policy else (kw if "model" in kw else None)
    if src is None:
        return None
    arb = "alone" if not policy else ("eq4" if fusion in (None, "blend") else fusion)
    return {
        "path": src.get("path") or src.get("model"),
        "version": src.get("version"),
        "sha256": src.get("sha256"),
        "arbitration": arb,
    }


def route_and_agent(route: str, agent: str):
    from sim.agents import make_agent
    from sim.road.routes import get_route

    return get_route(route), make_agent(agent)


def supervisor_of(args: argparse.Namespace):
    from sim.hil.supervisors import make_supervisor

    if getattr(args, "supervisor", None) is None:
        if getattr(args, "attention", "watch") != "watch":
            raise CliError("--attention needs --supervisor")
        return None
    return make_supervisor(
        args.supervisor,
        getattr(args, "budget", None),
        args.seed,
        attention=getattr(args, "attention", "watch"),
    )


def gate_of(args: argparse.Namespace, policy: tuple | None):
    """The robot gate of --gate-p-to / --gate-uncertainty (None without), or a CliError."""
    from sim.hil.gate import RobotGate

    p, u = args.gate_p_to, args.gate_uncertainty
    if p is None and u is None:
        return None
    if policy is None:
        raise CliError(
            "--gate-p-to / --gate-uncertainty need a base agent with --model beside it (eq. 4: "
            "MOBC's P_to and uncertainty; --agent learned drives alone)"
        )
    try:
        gate = RobotGate(p, u)
    except ValueError as e:
        raise CliError(str(e)) from None
    if u is not None:
        # The manifest of the checkpoint agent_spec verified says whether a posterior came.
        if not (getattr(args, "model_manifest", None) or {}).get("posterior"):
            raise CliError(
                "--gate-uncertainty needs a model with a posterior (hilobc train --mode bayes); "
                f"{policy[1]['path']} has none"
            )
    return gate


GATE_OPTIONS = ("tau_on", "tau_off", "dwell_s", "tau_share", "agree_steer", "max_hold_s")
"""The gate's numeric options (``sim.hil.fusion.FusionConfig`` fields, ``--tau-on`` ...)."""


def fusion_of(args: argparse.Namespace, policy: tuple | None):
    """The arbitration of --fusion and its options (None: the model's own, else eq. 4)."""
    from sim.hil.fusion import FusionConfig

    given = {k: getattr(args, k) for k in GATE_OPTIONS if getattr(args, k, None) is not None}
    flags = {k: True for k in ("brake_safe", "steer_only") if getattr(args, k)}
    if getattr(args, "side_yield", None) is not None:  # either mode
        flags["side_yield"] = args.side_yield
    if args.fusion is None and not given and not flags:
        return None
    if policy is None:
        raise CliError("--fusion and its options arbitrate a base agent and MOBC: add --model")
    if flags and args.fusion is None:
        # Without --fusion the model's own arbitration (its manifest) drives; a modifier alone
        # would silently replace that with eq. 4.
        raise CliError(
            "--brake-safe / --steer-only / --side-yield modify an arbitration: add --fusion "
            "blend or --fusion gate (without --fusion a model drives under its manifest's)"
        )
    if given and args.fusion != "gate":
        raise CliError(
            " / ".join("--" + k.replace("_", "-") for k in GATE_OPTIONS)
            + " are options of --fusion gate"
        )
    try:
        return FusionConfig(mode=args.fusion or "blend", **given, **flags)
    except (ValueError, TypeError) as e:
        raise CliError(str(e)) from None


def check_suite(args: argparse.Namespace) -> list[str]:
    """Validate --suite/--seed, --agent and --supervisor; the route ids, or a CliError."""
    from sim.hil.evaluate import resolve_suite

    try:
        ids = resolve_suite(args.suite, args.seed)
    except KeyError as e:
        raise CliError(str(e.args[0])) from None
    known = registered_agents()
    if args.agent not in known:
        raise CliError(f"unknown agent {args.agent!r}; known agents: {', '.join(known)}")
    if args.supervisor is not None and args.supervisor not in PROFILES:
        raise CliError(f"unknown supervisor {args.supervisor!r}; known: {', '.join(PROFILES)}")
    return ids


def open_db(url: str, create: bool = True):
    """``open_database`` with its errors as one line (``create=False`` for reading commands)."""
    from storage.engine import DatabaseError, redact_text
    from storage.migrate import SchemaError
    from storage.schema import open_database

    try:
        return open_database(url, create=create)
    except (SchemaError, DatabaseError) as e:
        raise CliError(redact_text(str(e), url)) from None


class CliError(Exception):
    pass


def db_errors() -> tuple[type[BaseException], ...]:
    from storage.engine import DatabaseError
    from storage.migrate import SchemaError

    return (DatabaseError, SchemaError)


def worker_count(requested: int, n_jobs: int, what: str) -> int:
    """``--workers`` capped at the work and the cores; says so when it caps."""
    from sim.jobs import effective_workers

    n = effective_workers(requested, n_jobs)
    if n < requested:
        print(
            f"note: --workers {requested} capped to {n} ({n_jobs} {what}, {os.cpu_count()} cores)",
            file=sys.stderr,
        )
    return n


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Shows meaningful defaults (not None/False) and keeps the examples' line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        d = action.default
        if d is None or d is False or d is argparse.SUPPRESS or "default" in h or action.required:
            return h
        return f"{h} (default: {d})"


SMOKE_HELP = "smoke = the fixed 6-route subset (long-00/01, short-00/01, tiny-00/01)"
SUITE_HELP = (
    f"smoke | full | long | short | tiny | comma-separated route ids ({SMOKE_HELP}; "
    "full = all 64 routes)"
)
MODEL_HELP = (
    "MOBC beside the agent, under the model's own arbitration (its manifest's fusion; eq. 4, "
    "a = P_to MOBC + (1 - P_to) agent, for a model without one, or as --fusion says; MOBC alone "
    "with --agent learned): a shipped model (pi0, weak-opt, medium-opt, strong-opt), a "
    ".safetensors path, 'active' or a version id (with --db)"
)
BUDGET_HELP = (
    "cap on the simulated supervisor's intervention frames per episode (15 Hz frames; "
    "0 = never intervene; default unlimited)"
)
Command = Callable[[str, str, str], argparse.ArgumentParser]
"""``cmd(name, help, example)``: a new subcommand's parser."""


def agent_arg(q: argparse.ArgumentParser, required: bool) -> None:
    kw: dict = {"required": True} if required else {"default": "expert"}
    default = "" if required else " (default: expert, the privileged reference driver)"
    q.add_argument(
        "--agent", metavar="AGENT", help=f"one of: {', '.join(registered_agents())}{default}", **kw
    )


def sup_arg(q: argparse.ArgumentParser) -> None:
    q.add_argument(
        "--supervisor", default=None, metavar="SUPERVISOR",
        help=f"simulated supervisor: {' | '.join(PROFILES)} (default: none)",
    )  # fmt: skip


def suite_args(q: argparse.ArgumentParser, seed_help: str) -> None:
    """``--suite``, ``--seed``, ``--agent`` (required) and ``--supervisor``: what every command
    that drives a suite takes (``collect``, ``eval``)."""
    q.add_argument("--suite", default="smoke", type=nonempty("--suite"), help=SUITE_HELP)
    q.add_argument("--seed", type=seed_type, default=0, help=seed_help)
    agent_arg(q, required=True)
    sup_arg(q)


def gate_args(q: argparse.ArgumentParser) -> None:
    from sim.hil.supervisors import ATTENTION

    g = q.add_argument_group("robot-gated intervention (sim.hil.gate; needs --model)")
    g.add_argument("--gate-p-to", type=float, default=None, metavar="P",
                   help="MOBC requests a takeover when its P_to exceeds P (0..1)")  # fmt: skip
    g.add_argument("--gate-uncertainty", type=float, default=None, metavar="U",
                   help="... or when its epistemic uncertainty exceeds U (a bayes model)")  # fmt: skip
    g.add_argument("--attention", choices=ATTENTION, default="watch",
                   help="the simulated supervisor watches every frame (default) or acts "
                   "only on requests: T over its threshold or the robot gate")  # fmt: skip
    from sim.hil.fusion import FUSIONS

    f = q.add_argument_group("arbitration of base and MOBC (sim.hil.fusion; needs --model)")
    f.add_argument("--fusion", choices=FUSIONS, default=None,
                   help="blend: the paper's eq. 4; gate: MOBC drives while P_to is high "
                   "(default: the model's manifest, else blend)")  # fmt: skip
    f.add_argument("--tau-on", type=float, default=None, help="gate: take over above (0.5)")
    f.add_argument("--tau-off", type=float, default=None, help="gate: hand back below (0.3)")
    f.add_argument("--dwell-s", type=float, default=None, help="gate: hold at least [s] (1)")
    f.add_argument("--tau-share", type=float, default=None, metavar="S",
                   help="gate: each model's tau_on is raised (never lowered) until at most S of "
                   "its held-out ordinary frames pass it; a model chosen so drives with its own")  # fmt: skip
    f.add_argument("--agree-steer", type=float, default=None, metavar="D",
                   help="gate: once P_to falls, hand back only when the base steers within D of "
                   "MOBC (or after --max-hold-s), not half-way through a manoeuvre")  # fmt: skip
    f.add_argument("--max-hold-s", type=float, default=None, metavar="S",
                   help="gate with --agree-steer: hand back anyway after S s (5)")  # fmt: skip
    f.add_argument("--side-yield", type=float, default=None, metavar="D",
                   help="the base steers on frames where the car's perception has a vehicle "
                   "beside it on the side MOBC would steer toward by more than D")  # fmt: skip
    f.add_argument("--brake-safe", action="store_true",
                   help="the larger brake wins, no throttle while either brakes (with "
                   "--steer-only: MOBC's brake counts while it steers)")  # fmt: skip
    f.add_argument("--steer-only", action="store_true",
                   help="MOBC's authority on the steering only")  # fmt: skip


def model_args(q: argparse.ArgumentParser) -> None:
    q.add_argument("--model", default=None, help=MODEL_HELP)
    q.add_argument(
        "--db",
        default=None,
        help="the model registry for --model active|ID (and --agent learned)",
    )


def arch_args(q: argparse.ArgumentParser) -> None:
    from trainer.model import BACKBONE_HELP, MOTION_INPUTS, VIEW_POOLS

    g = q.add_argument_group("MOBC architecture (a new model; a warm start keeps its parent's)")
    g.add_argument("--backbone", default=None, help=BACKBONE_HELP)
    g.add_argument("--motion-inputs", choices=list(MOTION_INPUTS), default=None,
                   help="motion fields read (default pose)")  # fmt: skip
    g.add_argument("--view-pool", choices=list(VIEW_POOLS), default=None,
                   help="per-view token: a 3x4 grid of cells (default) or one average")  # fmt: skip
    g.add_argument(
        "--window", type=positive_int, default=None, help="frames of history (default 4)"
    )
    g.add_argument("--no-route-targets", dest="route_targets", action="store_const",
                   const=False, default=None, help="do not read the route target points")  # fmt: skip
    g.add_argument("--no-state-encoder", action="store_const", const=True, default=None,
                   help="ablation: linear projections instead of the CNNs")  # fmt: skip
    g.add_argument("--no-transformer", action="store_const", const=True, default=None,
                   help="ablation: an MLP instead of the Transformer")  # fmt: skip


def workers_arg(q: argparse.ArgumentParser) -> None:
    q.add_argument(
        "--workers", type=positive_int, default=2,
        help="worker processes (capped at the routes and the cores)",
    )  # fmt: skip


def backend_arg(q: argparse.ArgumentParser) -> None:
    q.add_argument(
        "--backend", choices=["local", "ray"], default="local",
        help="local: worker processes here; ray: one Ray task per route, on the cluster at "
        "$RAY_ADDRESS or a local Ray with --workers CPUs (pip install '.[ray]')",
    )  # fmt: skip


def default_db() -> str:
    """The same database as `hilobc serve` (its Settings read HILOBC_DB_URL): a container or a
    station sets it once for every command."""
    return os.environ.get("HILOBC_DB_URL") or "sqlite:///data/hilobc.db"


def db_arg(q: argparse.ArgumentParser) -> None:
    q.add_argument(
        "--db", default=default_db(),
        help="a SQLite path (data/x.db) or URL (sqlite:///data/x.db, postgresql://user@host/db;"
             " default: $HILOBC_DB_URL, else sqlite:///data/hilobc.db)",
    )  # fmt: skip
