"""The ``hilobc`` command line.

Commands: ``routes``, ``drive``, ``render``, ``demo``. Bad input (an unknown route, agent or a
bad argument) prints a clear message and exits with code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_USAGE = 2


def _fail(msg: str) -> int:
    print(f"hilobc: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


PRETRAIN_NOISE = 0.15
"""Steer-noise peak of the D_Init that ``hilobc pretrain`` collects when there is none."""


def _int_at_least(minimum: int, what: str):  # noqa: ANN202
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


_positive_int = _int_at_least(1, "a positive integer")
_nonneg_int = _int_at_least(0, "a non-negative integer")


def cmd_routes(args: argparse.Namespace) -> int:
    from sim.routes import get_route, suite_ids

    rows = [get_route(rid).summary() for rid in suite_ids(args.seed)]
    if args.json:
        print(json.dumps(rows, indent=None))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"Route suite (seed {args.seed}): {len(rows)} routes")
    for col in (
        "id",
        "group",
        "scenarios",
        "length m",
        "limit s",
        "condition",
        "density",
        "instr.",
        "manoeuvres",
    ):
        t.add_column(col)
    for r in rows:
        t.add_row(
            r["id"],
            r["group"],
            ",".join(r["scenarios"]),
            f"{r['length_m']:.0f}",
            f"{r['time_limit_s']:.0f}",
            r["condition"],
            f"{r['density']:.1f}",
            str(r["instructions"]),
            str(r["manoeuvres"]),
        )
    Console().print(t)
    return 0


def _agent_spec(args: argparse.Namespace) -> tuple[str, dict]:
    """Map ``--agent learned [--model PATH | --db URL]`` to the plugin spec and its kwargs."""
    if args.agent != "learned":
        return args.agent, {}
    from trainer.agent import pi0_path

    model = getattr(args, "model", None)
    if not model:
        if not getattr(args, "db", None):
            raise KeyError("the learned agent needs --model PATH or --db URL (whose pi_0 it loads)")
        model = pi0_path(args.db)
    return "trainer.agent:learned", {"model": model}


def _resolve(route: str, agent: str, args: argparse.Namespace | None = None):  # noqa: ANN202
    from sim.agents import make_agent
    from sim.routes import get_route

    built = get_route(route)
    if args is not None:
        spec, kw = _agent_spec(args)
        return built, make_agent(spec, **kw)
    return built, make_agent(agent)


def _supervisor(args: argparse.Namespace):  # noqa: ANN202
    from sim.supervisors import make_supervisor

    if not getattr(args, "supervisor", None):
        return None
    return make_supervisor(args.supervisor, getattr(args, "budget", None), args.seed)


def cmd_drive(args: argparse.Namespace) -> int:
    from sim.episode import run_route

    try:
        built, ag = _resolve(args.route, args.agent, args)
        sup = _supervisor(args)
    except (KeyError, ValueError) as e:
        return _fail(str(e.args[0]))
    res = run_route(built, ag, seed=args.seed, supervisor=sup)
    if args.json:
        print(json.dumps(res.to_json()))
        return 0
    print(
        f"{res.route} with {res.agent}: DS {res.ds:.1f}  RC {res.rc:.1f}  IS {res.is_:.3f}  "
        f"({res.steps} steps, {res.duration_s:.1f} s simulated, {res.wall_s:.1f} s wall)"
    )
    if res.failure:
        print(f"  ended early: {res.failure}")
    if sup is not None:
        print(
            f"  supervisor {sup.name}: {res.interventions} interventions, {len(res.intervention_frames)} frames"
        )
    for inf in res.infractions:
        print(
            f"  frame {inf['frame']:5d}  {inf['type']:<20s} at ({inf['x']:.0f}, {inf['y']:.0f})  {inf['detail']}"
        )
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    import cv2

    from sim.episode import run_route

    try:
        built, ag = _resolve(args.route, args.agent)
    except KeyError as e:
        return _fail(str(e.args[0]))
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return _fail(f"cannot create output directory {out}: {e}")
    written = 0

    def save(world) -> None:  # noqa: ANN001
        nonlocal written
        if world.frame % args.every:
            return
        cams = world.render()
        for name, img in zip(("left", "middle", "right"), cams.views(), strict=True):
            if not cv2.imwrite(str(out / f"{world.frame:05d}_{name}.png"), img):
                raise OSError(f"could not write {out}")
        cv2.imwrite(str(out / f"{world.frame:05d}_bev.png"), world.render_birdseye())
        written += 1

    try:
        res = run_route(
            built, ag, seed=args.seed, observer=save, max_steps=args.frames * args.every
        )
    except OSError as e:
        return _fail(str(e))
    print(f"wrote {written} frames x 4 images to {out} ({res.route}, {built.spec.condition.name})")
    return 0


def _suite_agent_supervisor(args: argparse.Namespace) -> list[str]:
    """Validate --suite/--seed, --agent and --supervisor; the route ids, or a _CliError."""
    from sim.agents import registered_agents
    from sim.evaluate import resolve_suite
    from sim.supervisors import PROFILES

    try:
        ids = resolve_suite(args.suite, args.seed)
    except KeyError as e:
        raise _CliError(str(e.args[0])) from None
    known = [*registered_agents(), "learned"]
    if args.agent not in known:
        raise _CliError(f"unknown agent {args.agent!r}; known agents: {', '.join(known)}")
    if args.supervisor and args.supervisor not in PROFILES:
        raise _CliError(f"unknown supervisor {args.supervisor!r}; known: {', '.join(PROFILES)}")
    return ids


def cmd_eval(args: argparse.Namespace) -> int:
    from sim.evaluate import evaluate

    try:
        ids = _suite_agent_supervisor(args)
    except _CliError as e:
        return _fail(str(e))
    from tqdm import tqdm

    bar = tqdm(
        total=len(ids), desc=f"eval {args.agent}", unit="route", disable=args.json, file=sys.stderr
    )
    try:
        spec, kw = _agent_spec(args)
    except KeyError as e:
        return _fail(str(e.args[0]))
    res = evaluate(
        ids,
        spec,
        agent_kwargs=kw,
        seed=args.seed,
        workers=args.workers,
        supervisor=args.supervisor,
        budget=args.budget,
        progress=lambda r: bar.update(1),
    )
    bar.close()
    if args.json:
        print(json.dumps(res))
        return 0
    from rich.console import Console
    from rich.table import Table

    title = (
        f"{args.agent}"
        + (f" + {args.supervisor} supervisor" if args.supervisor else "")
        + f" on {args.suite} (seed {args.seed})"
    )
    t = Table(title=title)
    for col in ("group", "routes", "DS", "RC", "IS"):
        t.add_column(col)
    for g, v in res["groups"].items():
        t.add_row(g, str(v["n"]), f"{v['ds']:.1f}", f"{v['rc']:.1f}", f"{v['is']:.3f}")
    Console().print(t)
    return 0


def _open_db(url: str):  # noqa: ANN202
    from storage.migrate import SchemaError
    from storage.schema import open_database

    try:
        return open_database(url)
    except SchemaError as e:
        raise _CliError(str(e)) from None
    except Exception as e:  # sqlalchemy ArgumentError / OperationalError: bad URL or unreachable
        raise _CliError(f"cannot open database {url!r}: {e}") from None


class _CliError(Exception):
    pass


def cmd_db(args: argparse.Namespace) -> int:
    from storage.engine import make_engine
    from storage.migrate import current_revision, head_revision, upgrade

    try:
        engine = make_engine(args.db)
        if args.action == "upgrade":
            rev = upgrade(engine)
            print(f"{args.db}: at revision {rev} (head {head_revision()})")
        else:
            print(f"{args.db}: revision {current_revision(engine)} (head {head_revision()})")
    except Exception as e:  # noqa: BLE001
        return _fail(f"database {args.db!r}: {e}")
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    from server.recording import _collect_one

    try:
        ids = _suite_agent_supervisor(args)
    except _CliError as e:
        return _fail(str(e))
    if not 1 <= args.quality <= 100:
        return _fail("--quality must be in 1..100")
    if not 0.0 <= args.noise <= 1.0:
        return _fail("--noise must be in [0, 1] (peak steer perturbation)")
    try:
        engine = _open_db(args.db)
    except _CliError as e:
        return _fail(str(e))
    engine.dispose()
    jobs = [
        (
            args.db,
            rid,
            args.agent,
            args.supervisor,
            args.seed,
            args.quality,
            not args.no_images,
            args.noise,
        )
        for rid in ids
    ]
    results = []
    bar = tqdm(total=len(jobs), desc=f"collect {args.agent}", unit="route", file=sys.stderr)
    with ProcessPoolExecutor(max_workers=args.workers) as ex:
        futs = [ex.submit(_collect_one, j) for j in jobs]
        for f in as_completed(futs):
            r = f.result()
            results.append(r)
            bar.update(1)
            bar.set_postfix(frames=sum(x["frames_written"] for x in results))
    bar.close()
    frames = sum(r["frames_written"] for r in results)
    iv = sum(r["interventions"]["frames"] for r in results)
    print(
        f"collected {len(results)} episodes, {frames} frames ({iv} intervention frames) into {args.db}"
    )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from storage.export import export_parquet

    if args.format != "parquet":
        return _fail(f"unknown format {args.format!r}; supported: parquet")
    try:
        engine = _open_db(args.db)
    except _CliError as e:
        return _fail(str(e))
    try:
        counts = export_parquet(engine, args.out)
    except OSError as e:
        return _fail(f"cannot write to {args.out}: {e}")
    print(
        f"exported {counts['episodes']} episodes, {counts['frames']} frames to {args.out}/frames.parquet"
    )
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from server.training import TrainingError, run_training
    from storage.migrate import SchemaError

    role = "pi0" if args.cmd == "pretrain" else "candidate"
    if role == "pi0":
        try:
            engine = _open_db(args.db)
        except _CliError as e:
            return _fail(str(e))
        from storage.datasets import d_init

        if not d_init(engine):
            print(
                "no D_Init in the database yet: collecting expert drives (steering noise, smoke suite, seed 1) first"
            )
            # Seed 1: training routes disjoint from the fixed evaluation suite (seed 0); with
            # steering-noise injection, so D_Init shows recoveries (sim/noise.py).
            ns = argparse.Namespace(
                suite="smoke",
                seed=1,
                noise=PRETRAIN_NOISE,
                agent="expert",
                supervisor=None,
                db=args.db,
                workers=2,
                quality=85,
                no_images=False,
            )
            code = cmd_collect(ns)
            if code:
                return code
    try:
        out = run_training(
            args.db,
            scale=args.scale,
            init=getattr(args, "init", "none"),
            out_dir=args.out,
            role=role,
            epochs=args.epochs,
            max_samples=args.max_samples,
            max_frames=args.max_frames,
            workers=args.workers,
        )
    except (TrainingError, SchemaError, ValueError) as e:
        return _fail(str(e))
    last = out["history"][-1]
    da = "n/a (no intervention frames)" if last["val_da"] is None else f"{last['val_da']:.1f} %"
    print(
        f"round {out['round']}: model version {out['model_version']} ({'pi_0, active' if role == 'pi0' else 'candidate'}) "
        f"-> {out['checkpoint']}"
    )
    print(
        f"  last epoch: loss {last['loss']:.3f}  L_act {last['l_act']:.3f}  L_brk {last['l_brk']:.3f}  "
        f"L_to {last['l_to']:.3f}  val DA {da}  val action error {last['val_action_error']:.3f}"
    )
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from sim.episode import run_route
    from sim.routes import get_route

    print(
        "HiL-OBC Lab demo: the expert drives a short route headless (the live server comes later)."
    )
    built = get_route(args.route)
    s = built.summary()
    print(f"route {s['id']}: {', '.join(s['scenarios'])}, {s['length_m']:.0f} m, {s['condition']}")
    for ins in built.instructions:
        print(f"  at {ins.s:6.1f} m: {ins.text}")
    res = run_route(built, "expert", seed=0)
    print(
        f"score: DS {res.ds:.1f}  RC {res.rc:.1f}  IS {res.is_:.3f}  "
        f"({res.steps} steps = {res.duration_s:.1f} s simulated in {res.wall_s:.1f} s)"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hilobc", description="HiL-OBC Lab: human-in-the-loop online behaviour cloning"
    )
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("routes", help="list the route suite")
    r.add_argument("--seed", type=_nonneg_int, default=0, help="suite seed (0 = the fixed suite)")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_routes)

    d = sub.add_parser("drive", help="drive one route headless and print its score")
    d.add_argument("--route", required=True, help="route id, e.g. tiny-03 or s777/long-03")
    d.add_argument("--agent", default="expert")
    d.add_argument("--seed", type=_nonneg_int, default=0, help="episode seed (traffic)")
    d.add_argument("--model", default=None, help="--agent learned: a MOBC checkpoint")
    d.add_argument("--db", default=None, help="--agent learned: use this database's pi_0")
    d.add_argument(
        "--supervisor", default=None, help="simulated supervisor: experienced | inexperienced"
    )
    d.add_argument(
        "--budget",
        type=_nonneg_int,
        default=None,
        help="intervention frame budget (default unlimited)",
    )
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=cmd_drive)

    ev = sub.add_parser("eval", help="evaluate an agent on a suite (parallel processes)")
    ev.add_argument("--suite", default="smoke", help="smoke | full | long | short | tiny")
    ev.add_argument("--seed", type=_nonneg_int, default=0, help="draw the suite from this seed")
    ev.add_argument("--agent", required=True)
    ev.add_argument("--supervisor", default=None)
    ev.add_argument("--model", default=None, help="--agent learned: a MOBC checkpoint")
    ev.add_argument("--db", default=None, help="--agent learned: use this database's pi_0")
    ev.add_argument("--budget", type=_nonneg_int, default=None)
    ev.add_argument("--workers", type=_positive_int, default=2)
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=cmd_eval)

    rn = sub.add_parser("render", help="write PNGs of the three views and a bird's-eye view")
    rn.add_argument("--route", required=True)
    rn.add_argument("--frames", type=_positive_int, default=10)
    rn.add_argument("--every", type=_positive_int, default=1, help="save every N-th step")
    rn.add_argument("--out", required=True)
    rn.add_argument("--agent", default="expert")
    rn.add_argument("--seed", type=_nonneg_int, default=0)
    rn.set_defaults(func=cmd_render)

    db = sub.add_parser("db", help="database schema: upgrade (Alembic) or show the revision")
    db.add_argument("action", choices=["upgrade", "revision"])
    db.add_argument("--db", default="sqlite:///data/hilobc.db")
    db.set_defaults(func=cmd_db)

    co = sub.add_parser("collect", help="run headless episodes into the database")
    co.add_argument("--suite", default="smoke")
    co.add_argument("--seed", type=_nonneg_int, default=0)
    co.add_argument("--agent", required=True)
    co.add_argument("--supervisor", default=None)
    co.add_argument("--db", default="sqlite:///data/hilobc.db")
    co.add_argument("--workers", type=_positive_int, default=2)
    co.add_argument("--quality", type=int, default=85, help="JPEG quality of the camera views")
    co.add_argument("--no-images", action="store_true", help="do not render or store camera views")
    co.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="peak steer perturbation for expert data (DART, sim/noise.py), e.g. 0.15; 0 = none",
    )
    co.set_defaults(func=cmd_collect)

    ex_ = sub.add_parser("export", help="export the database to Parquet")
    ex_.add_argument("--db", default="sqlite:///data/hilobc.db")
    ex_.add_argument("--out", required=True)
    ex_.add_argument("--format", default="parquet")
    ex_.set_defaults(func=cmd_export)

    for name, helptext in (
        ("train", "one MOBC training round on D_EH; registers a candidate"),
        ("pretrain", "train pi_0 on D_Init (collects it first if missing)"),
    ):
        tr = sub.add_parser(name, help=helptext)
        tr.add_argument("--db", default="sqlite:///data/hilobc.db")
        tr.add_argument("--scale", choices=["smoke", "paper"], default="smoke")
        if name == "train":
            tr.add_argument(
                "--init",
                choices=["active", "none", "auto"],
                default="auto",
                help="warm-start from the active model (auto: when there is one)",
            )
        tr.add_argument("--out", default="data/models")
        tr.add_argument(
            "--epochs", type=_positive_int, default=None, help="override the scale's epochs"
        )
        tr.add_argument(
            "--max-samples", type=_positive_int, default=None, help="cap training samples per epoch"
        )
        tr.add_argument(
            "--max-frames",
            type=_positive_int,
            default=None,
            help="train on the oldest episodes holding at most this many frames",
        )
        tr.add_argument(
            "--workers", type=_nonneg_int, default=0, help="DataLoader worker processes"
        )
        tr.set_defaults(func=cmd_train)

    dm = sub.add_parser("demo", help="headless demo drive (what `make run` starts)")
    dm.add_argument("--route", default="short-01")
    dm.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = args.func(args)
    except KeyError as e:
        code = _fail(str(e.args[0]))
    raise SystemExit(code)


if __name__ == "__main__":
    main()
