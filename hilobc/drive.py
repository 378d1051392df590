"""``hilobc agents | routes | drive | replay | render | eval``: the simulator's commands (one
drive, a video or frames of it, a scored suite)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hilobc.common import (
    BUDGET_HELP,
    CliError,
    Command,
    agent_arg,
    agent_spec,
    backend_arg,
    check_suite,
    console,
    db_arg,
    fail,
    fusion_of,
    gate_args,
    gate_of,
    model_args,
    model_json,
    nonempty,
    nonneg_int,
    open_db,
    positive_int,
    route_and_agent,
    seed_type,
    suite_args,
    sup_arg,
    supervisor_of,
    worker_count,
    workers_arg,
)


def cmd_agents(args: argparse.Namespace) -> int:
    from sim.agents.base import agent_entries, describe_agent

    rows = []
    for name, e in agent_entries().items():
        try:
            desc = describe_agent(name)
        except Exception as ex:  # noqa: BLE001  (a broken plugin is listed, with why)
            desc = f"(cannot be loaded: {type(ex).__name__}: {ex})"
        rows.append({"name": name, "source": e.source, "target": e.target, "description": desc})
    if args.json:
        print(json.dumps(rows))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table("agent", "from", "description")
    for r in rows:
        t.add_row(r["name"], r["source"], r["description"])
    Console().print(t)
    return 0


def cmd_routes(args: argparse.Namespace) -> int:
    from sim.road.routes import get_route, suite_ids

    rows = [get_route(rid).summary() for rid in suite_ids(args.seed)]
    if args.json:
        print(json.dumps(rows, indent=None))
        return 0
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
    console().print(t)
    return 0


def cmd_drive(args: argparse.Namespace) -> int:
    from sim.agents import make_agent
    from sim.agents.base import make_policy
    from sim.hil.episode import run_route
    from sim.road.routes import get_route

    try:
        built = get_route(args.route)
        spec, kw, policy = agent_spec(args)
        ag = make_agent(spec, **kw)
        sup = supervisor_of(args)
        gate = gate_of(args, policy)
        fusion = fusion_of(args, policy)
    except CliError as e:
        return fail(str(e))
    except (KeyError, ValueError) as e:
        return fail(str(e.args[0]))
    if policy or spec == "learned":
        import torch

        torch.set_num_threads(1)  # one episode: a single-sample forward pass per frame
    pol = make_policy(policy[0], **policy[1]) if policy else None
    if args.video:
        from sim.video import DriveRecorder

        try:
            with DriveRecorder(args.video) as vr:
                res = run_route(built, ag, seed=args.seed, supervisor=sup, policy=pol, gate=gate,
                                fusion=fusion, cameras=True, observer=vr.observe,
                                on_frame=vr.on_frame)  # fmt: skip
        except OSError as e:
            return fail(f"cannot write the video {args.video}: {e}")
        print(f"wrote {vr.writer.frames} frames to {args.video}", file=sys.stderr)
    else:
        res = run_route(built, ag, seed=args.seed, supervisor=sup, policy=pol, gate=gate,
                        fusion=fusion)  # fmt: skip
    model = model_json(kw, policy, res.fusion)
    if args.json:
        print(json.dumps(res.to_json() | {"model": model}))
        return 0
    with_model = f" + MOBC {model['version'] or model['path']} ({res.fusion})" if policy else ""
    print(
        f"{res.route} with {res.agent}{with_model}: DS {res.ds:.1f}  RC {res.rc:.1f}  IS {res.is_:.3f}  "
        f"({res.steps} steps, {res.duration_s:.1f} s simulated, {res.wall_s:.1f} s wall)"
    )
    if res.p_to_mean is not None:
        print(f"  P_to: mean {res.p_to_mean:.3f}, > 0.5 on {100 * res.p_to_high:.1f} % of frames")
        print(f"  fusion {res.fusion}: MOBC held control on {100 * res.mobc_share:.1f} % of frames")
        if "side yield" in (res.fusion or ""):
            print(f"  the base kept the steering beside a car on {res.side_yields} frames")
    if res.uncertainty_mean is not None:
        print(f"  uncertainty: mean {res.uncertainty_mean:.4f}, max {res.uncertainty_max:.4f}")
    if gate is not None:
        print(f"  robot gate: {res.requests} takeover requests, {res.request_frames} frames")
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


def cmd_replay(args: argparse.Namespace) -> int:
    from workflow.videos import VideoError, episode_video

    try:
        engine = open_db(args.db, create=False)
    except CliError as e:
        return fail(str(e))
    try:
        n = episode_video(engine, args.episode, args.video)
    except VideoError as e:
        return fail(str(e))
    except OSError as e:
        return fail(f"cannot write the video {args.video}: {e}")
    finally:
        engine.dispose()
    print(f"wrote episode {args.episode}: {n} frames to {args.video}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    import cv2

    from sim.hil.episode import run_route
    from sim.vocab import VIEWS

    try:
        built, ag = route_and_agent(args.route, args.agent)
    except KeyError as e:
        return fail(str(e.args[0]))
    if (args.out is None) == (args.video is None):
        return fail("give --out DIR (PNGs) or --video MP4")
    if args.video:
        from sim.video import DriveRecorder

        try:
            with DriveRecorder(args.video) as vr:
                run_route(built, ag, seed=args.seed, cameras=True, observer=vr.observe,
                          on_frame=vr.on_frame, max_steps=args.frames * args.every)  # fmt: skip
        except OSError as e:
            return fail(f"cannot write the video {args.video}: {e}")
        print(f"wrote {vr.writer.frames} frames to {args.video} ({built.spec.id})")
        return 0
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return fail(f"cannot create output directory {out}: {e}")
    written = 0

    def save(world) -> None:
        nonlocal written
        if world.frame % args.every:
            return
        cams = world.render()
        for name, img in zip(VIEWS, cams.views(), strict=True):
            if not cv2.imwrite(str(out / f"{world.frame:05d}_{name}.png"), img):
                raise OSError(f"could not write {out}")
        cv2.imwrite(str(out / f"{world.frame:05d}_bev.png"), world.render_birdseye())
        written += 1

    try:
        res = run_route(
            built, ag, seed=args.seed, observer=save, max_steps=args.frames * args.every
        )
    except OSError as e:
        return fail(str(e))
    print(f"wrote {written} frames x 4 images to {out} ({res.route}, {built.spec.condition.name})")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from sim.hil.evaluate import evaluate

    try:
        ids = check_suite(args)
    except CliError as e:
        return fail(str(e))
    from tqdm import tqdm

    try:
        spec, kw, policy = agent_spec(args)
        gate = gate_of(args, policy)
        fusion = fusion_of(args, policy)
        if args.attention != "watch" and args.supervisor is None:
            raise CliError("--attention needs --supervisor")
    except CliError as e:
        return fail(str(e))
    workers = worker_count(args.workers, len(ids), "routes")
    bar = tqdm(
        total=len(ids), desc=f"eval {args.agent}", unit="route", disable=args.json, file=sys.stderr
    )
    try:
        res = evaluate(
            ids,
            spec,
            agent_kwargs=kw,
            seed=args.seed,
            workers=workers,
            supervisor=args.supervisor,
            budget=args.budget,
            progress=lambda r: bar.update(1),
            policy=policy,
            gate=gate,
            attention=args.attention,
            fusion=fusion,
            backend=args.backend,
        )
    finally:
        bar.close()
    res["model"] = model_json(kw, policy, (res["routes"] or [{}])[0].get("fusion"))
    if args.json:
        print(json.dumps(res))
        return 0
    from rich.table import Table

    title = (
        f"{args.agent}"
        + (f" + MOBC {res['model']['version'] or res['model']['path']}" if policy else "")
        + (f" + {args.supervisor} supervisor" if args.supervisor else "")
        + f" on {args.suite} (seed {args.seed})"
    )
    t = Table(title=title)
    unc = bool(res["groups"]) and all("uncertainty_mean" in v for v in res["groups"].values())
    cols = ["group", "routes", "DS", "RC", "IS"]
    cols += ["mean P_to", "P_to > 0.5", "MOBC drives"] if policy else []
    cols += ["uncertainty"] if unc else []
    cols += ["intervention frames"] if args.supervisor else []
    cols += ["robot requests"] if gate is not None else []
    for col in cols:
        t.add_column(col)
    for g, v in res["groups"].items():
        extra = (
            [f"{v['p_to_mean']:.3f}", f"{100 * v['p_to_high']:.1f} %",
             f"{100 * v.get('mobc_share', 0.0):.1f} %"]
            if policy else []
        )  # fmt: skip
        extra += [f"{v['uncertainty_mean']:.4f}"] if unc else []
        extra += [str(v["intervention_frames"])] if args.supervisor else []
        extra += [str(v["requests"])] if gate is not None else []
        t.add_row(g, str(v["n"]), f"{v['ds']:.1f}", f"{v['rc']:.1f}", f"{v['is']:.3f}", *extra)
    console().print(t)
    return 0


def add_commands(cmd: Command) -> None:
    """Register this group's commands (``cmd`` makes a subcommand parser)."""
    ag = cmd("agents", "list the agents: built-in and plugins (entry points of hilobc.agents)",
             "hilobc agents --json")  # fmt: skip
    ag.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ag.set_defaults(func=cmd_agents)

    r = cmd("routes", "list the route suite", "hilobc routes --seed 7 --json | head -c 300")
    r.add_argument("--seed", type=seed_type, default=0, help="suite seed (0 = the fixed suite)")
    r.add_argument("--json", action="store_true", help="print JSON instead of a table")
    r.set_defaults(func=cmd_routes)

    d = cmd(
        "drive", "drive one route headless and print its score",
        "hilobc drive --route tiny-02 --agent weak --supervisor experienced --json",
    )  # fmt: skip
    d.add_argument(
        "--route", required=True, type=nonempty("--route"),
        help="route id, e.g. tiny-03 or s777/long-03",
    )  # fmt: skip
    agent_arg(d, required=False)
    d.add_argument("--seed", type=seed_type, default=0, help="episode seed (traffic)")
    model_args(d)
    sup_arg(d)
    d.add_argument("--budget", type=nonneg_int, default=None, help=BUDGET_HELP)
    gate_args(d)
    d.add_argument("--json", action="store_true", help="print the result as JSON")
    d.add_argument("--video", default=None, type=nonempty("--video"), metavar="MP4",
                   help="also write the drive as an H.264 video: the three views, the "
                   "bird's-eye view and a HUD (who drives, instruction, speed, T, P_to, "
                   "infractions)")  # fmt: skip
    d.set_defaults(func=cmd_drive)

    rp = cmd("replay", "render a recorded episode from its stored frames as a video",
             "hilobc replay --db data/hilobc.db --episode 3 --video results/ep3.mp4")  # fmt: skip
    db_arg(rp)
    rp.add_argument("--episode", required=True, type=positive_int, help="episode id")
    rp.add_argument("--video", required=True, type=nonempty("--video"), metavar="MP4",
                    help="the MP4 to write")  # fmt: skip
    rp.set_defaults(func=cmd_replay)

    ev = cmd(
        "eval", "evaluate an agent on a suite (parallel processes)",
        "hilobc eval --suite smoke --agent greedy --workers 2",
    )  # fmt: skip
    suite_args(ev, "draw the suite from this seed")
    model_args(ev)
    ev.add_argument("--budget", type=nonneg_int, default=None, help=BUDGET_HELP)
    gate_args(ev)
    workers_arg(ev)
    backend_arg(ev)
    ev.add_argument("--json", action="store_true", help="print the result as JSON")
    ev.set_defaults(func=cmd_eval)

    rn = cmd(
        "render", "write PNGs of the three views and a bird's-eye view",
        "hilobc render --route tiny-00 --frames 3 --out results/render",
    )  # fmt: skip
    rn.add_argument("--route", required=True, type=nonempty("--route"))
    rn.add_argument("--frames", type=positive_int, default=10, help="frames to save")
    rn.add_argument("--every", type=positive_int, default=1, help="save every N-th step")
    rn.add_argument("--out", default=None, type=nonempty("--out"),
                    help="output directory for the PNGs")  # fmt: skip
    rn.add_argument("--video", default=None, type=nonempty("--video"), metavar="MP4",
                    help="write the frames as an H.264 video with the HUD instead")  # fmt: skip
    agent_arg(rn, required=False)
    rn.add_argument("--seed", type=seed_type, default=0)
    rn.set_defaults(func=cmd_render)
