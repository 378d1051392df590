"""Replay one round of a finished loop with other training options, on a copy of its database.

A round is a deterministic function of its drives: retraining round R of a
``bench/loop_gain.py`` run on the episodes it had (the oldest, as many frames as its dataset
snapshot), with the run's options plus the ones given here (``--calibration-folds K``), and
validating the candidate against pi_opt on the run's validation routes with the rounds' own
rule (``workflow.rounds.conclude_round``; pi_opt's validation is the run's, cached in the
registry), answers "what would that round have decided with this option" without driving the
deployments again. While every earlier round of the run was refused, pi_0 deployed them all,
so replaying each round in turn *is* a fresh run with the option. The original candidate's
weights are compared with the replay's, to show what changed.

    python bench/round_replay.py --run results/loop_gain.json --agent strong \\
        --db results/loop/strong.db --round 2 --calibration-folds 4

Prints a table and writes ``results/round_replay_<agent>_r<R>.json``; the database is copied
to ``results/replay/``, the original is not touched.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _frames_of(db: Path, round_no: int) -> tuple[int, list[int], str | None]:
    """(frames of round ``round_no``'s episodes, those episodes, its candidate's checkpoint)."""
    from sqlalchemy import func, select
    from sqlalchemy.orm import Session

    from storage.models import Frame, ModelVersion, TrainingRound
    from storage.schema import open_database

    e = open_database(f"sqlite:///{db}", create=False)
    with Session(e) as c:
        rows = c.scalars(select(TrainingRound).order_by(TrainingRound.id)).all()
        if not 1 <= round_no <= len(rows):
            raise SystemExit(f"round_replay: the database has {len(rows)} round(s), not {round_no}")
        r = rows[round_no - 1]
        eps = sorted((r.dataset_snapshot or {}).get("episodes") or [])
        if not eps:
            raise SystemExit(f"round_replay: round {round_no} has no dataset snapshot")
        n = c.execute(select(func.count()).where(Frame.episode_id.in_(eps))).scalar_one()
        ckpt = None
        if r.model_version_id is not None:
            ckpt = c.execute(
                select(ModelVersion.checkpoint_path).where(ModelVersion.id == r.model_version_id)
            ).scalar_one_or_none()
    e.dispose()
    return int(n), eps, ckpt


def _relink(db: Path, dirs: list[Path]) -> list[str]:
    """Point the copy's model versions whose checkpoint is gone (a run made in a worktree since
    removed) at a file of the same name in ``dirs`` that passes the registry's sha256."""
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    from storage.models import ModelVersion
    from storage.schema import open_database
    from trainer.checkpoint import CheckpointError, load_checkpoint

    e = open_database(f"sqlite:///{db}", create=False)
    moved = []
    with Session(e) as s:
        for mv in s.scalars(select(ModelVersion)):
            if Path(mv.checkpoint_path).exists():
                continue
            for d in dirs:
                cand = d / Path(mv.checkpoint_path).name
                try:
                    load_checkpoint(str(cand), expected_sha256=mv.sha256)
                except (CheckpointError, OSError):
                    continue
                moved.append(f"v{mv.id}: {mv.checkpoint_path} -> {cand}")
                mv.checkpoint_path = str(cand.resolve())
                break
        s.commit()
    e.dispose()
    return moved


def _same_weights(a: str | None, b: str) -> bool | None:
    if a is None or not Path(a).exists():
        return None
    import torch
    from safetensors.torch import load_file

    x, y = load_file(a), load_file(b)
    return x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="the run's bench/loop_gain.py JSON")
    ap.add_argument("--agent", required=True, help="the run's agent to replay")
    ap.add_argument("--db", required=True, help="the run's loop database (SQLite; copied)")
    ap.add_argument("--round", type=int, required=True, help="the round to replay (1, 2, ...)")
    ap.add_argument("--calibration-folds", type=int, default=None, metavar="K",
                    help="hilobc rounds --calibration-folds")  # fmt: skip
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "results"))
    args = ap.parse_args()
    try:
        run = json.loads(Path(args.run).read_text())["agents"][args.agent]
    except (OSError, ValueError, KeyError) as e:
        print(f"round_replay: no run of {args.agent!r} in {args.run}: {e}", file=sys.stderr)
        return 2
    src = Path(args.db)
    if not src.is_file():
        print(f"round_replay: no database at {src}", file=sys.stderr)
        return 2
    opts = dict(run["train_options"])
    if args.calibration_folds:
        opts["calibration_folds"] = args.calibration_folds
    from trainer.train import TrainConfig

    try:
        TrainConfig(**opts)
    except ValueError as e:
        print(f"round_replay: {e}", file=sys.stderr)
        return 2

    import torch

    torch.set_num_threads(2)
    from storage import registry
    from storage.schema import open_database
    from workflow.rounds import RoundsConfig, conclude_round
    from workflow.scales import route_sets
    from workflow.training import run_training

    out = Path(args.out)
    work = out / "replay" / f"{args.agent}_r{args.round}"
    work.mkdir(parents=True, exist_ok=True)
    db = work / "loop.db"
    shutil.copyfile(src, db)
    for line in _relink(db, [ROOT / "trainer" / "models", src.parent / f"{args.agent}-models"]):
        print(f"relinked {line}", file=sys.stderr)
    frames, eps, original = _frames_of(db, args.round)
    url = f"sqlite:///{db}"
    cfg = RoundsConfig(url=url, agent=args.agent, supervisor="experienced", rounds=args.round,
                       scale=run["scale"], workers=args.workers, init_model=None,
                       capacity=run["capacity"], out_dir=str(work / "models"), mode=run["mode"],
                       train_options=opts, fusion=run["fusion"])  # fmt: skip
    t0 = time.perf_counter()
    trained = run_training(
        url, scale="smoke", init="active", out_dir=cfg.out_dir, role="candidate",
        trigger="request", mode=cfg.mode, options=opts, fusion=cfg.fusion, max_frames=frames,
    )  # fmt: skip
    train_s = time.perf_counter() - t0
    if sorted(trained["dataset"]["episodes"]) != eps:
        print("round_replay: the replay's episodes are not the round's", file=sys.stderr)
        return 1
    engine = open_database(url, create=False)
    opt = registry.active(engine)
    summary = conclude_round(engine, cfg, trained, opt, route_sets(cfg.scale)["validate"],
                             args.round, "request")  # fmt: skip
    res = {
        "agent": args.agent, "round": args.round, "train_options": opts,
        "episodes": len(eps), "frames": frames,
        "same_weights_as_original": _same_weights(original, trained["checkpoint"]),
        "train_s": round(train_s, 1), "wall_s": round(time.perf_counter() - t0, 1),
        "summary": summary,
    }  # fmt: skip
    path = out / f"round_replay_{args.agent}_r{args.round}.json"
    path.write_text(json.dumps(res, indent=1, default=str))
    p = summary.get("p_to") or {}
    c = p.get("crossfit") or {}
    print(f"| agent | round | options | same weights | P_to AUROC held-out / out of fold | "
          f"calibration | val DS cand. vs pi_opt | dDS +- SE | dIS | MOBC holds | promoted |\n"
          f"| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n"
          f"| {args.agent} | {args.round} | {json.dumps(opts)} | "
          f"{res['same_weights_as_original']} | {p.get('auroc')} / {c.get('auroc', '-')} | "
          f"{p.get('calibration')} | {summary['val_ds']} vs {summary['val_ds_opt']} | "
          f"{summary['delta_ds']:+.2f} +- {summary['delta_ds_se']:.2f} | "
          f"{summary['delta_is']:+.3f} | {summary['val_mobc_share']} | "
          f"{summary['promoted']} ({summary['why']}) |")  # fmt: skip
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
