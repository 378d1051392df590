"""Training rounds from a database: D_EH (or D_Init for pi_0) -> train_round -> a checkpoint
registered as a model version. Composes storage and trainer."""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import Engine, func, select

from sim.jobs import JobStopped
from storage import registry
from storage.datasets import (
    d_eh_split,
    d_init,
    episode_folds,
    episode_keys,
    refs_of,
    split_by_episode,
    takeover_frames,
)
from storage.engine import write_transaction
from storage.lifecycle import owner_token
from storage.models import ROUND_TRIGGER, Episode, Frame, TrainingRound
from storage.schema import open_database
from trainer.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from trainer.dataset import FrameWindowDataset
from trainer.model import Mobc, MobcConfig
from trainer.train import RoundStopped, TrainConfig, train_round

PRETRAIN_NOISE = 0.15
"""Steer-noise peak of the D_Init that ``hilobc pretrain`` collects when there is none."""


def ensure_d_init(engine: Engine, url: str, workers: int = 2) -> None:
    """Collect D_Init when the database has none: the expert on the seed-1 smoke suite (routes
    disjoint from the seed-0 evaluation suite) with steering-noise injection, so D_Init shows
    recoveries (sim/hil/noise.py)."""
    if d_init(engine):
        return
    from sim.hil.evaluate import resolve_suite
    from workflow.recording import collect_routes

    print(
        "no D_Init in the database yet: collecting expert drives (steering noise, smoke suite, "
        "seed 1) first",
        file=sys.stderr,
    )
    ids = resolve_suite("smoke", 1)
    collect_routes(
        url, ids, "expert", {}, None, None, 1, workers, noise=PRETRAIN_NOISE, desc="collect D_Init"
    )


class TrainingError(RuntimeError):
    """Training could not run (with the reason)."""


def end_round(
    engine: Engine,
    round_id: int,
    status: str,
    metrics: dict | None = None,
    error: str | None = None,
) -> None:
    """Close a round left running by ``run_training(finalize=False)``: its status, extra
    metrics merged into the round's, and the error of a failed or aborted one."""

    def close(s):
        r = s.get(TrainingRound, round_id)
        r.status, r.finished_at = status, datetime.now(UTC)
        if metrics:
            r.metrics = {**(r.metrics or {}), **metrics}
        if error is not None:
            r.error = error[:2000]

    write_transaction(engine, close)


def _crossfit_sets(engine: Engine, url: str, train: list, cfg: TrainConfig, seed: int) -> tuple:
    """``(natural_ds, folds)`` for ``trainer.heads.cross_fit``: the training side's deployment
    episodes dealt into ``cfg.calibration_folds`` folds by drive, and their P_to frames."""
    eps = {r.episode_id for r in train if r.to_label}
    if len(eps) < cfg.calibration_folds:
        raise TrainingError(
            f"calibration_folds {cfg.calibration_folds} needs as many training deployment "
            f"episodes; there are {len(eps)}"
        )
    folds = episode_folds(eps, cfg.calibration_folds, seed, episode_keys(engine))
    natural = FrameWindowDataset(
        url, takeover_frames(engine, eps), cfg.model.window, image_hw=cfg.model.image_hw
    )
    return natural, folds


def _oldest_episodes(engine: Engine, max_frames: int) -> set[int]:
    """Ids of the oldest episodes whose frames add up to at most ``max_frames`` (>= 1 episode)."""
    if max_frames < 1:
        raise TrainingError("max_frames must be >= 1")
    with engine.connect() as c:
        rows = c.execute(
            select(Frame.episode_id, func.count())
            .group_by(Frame.episode_id)
            .order_by(Frame.episode_id)
        ).all()
    out: set[int] = set()
    total = 0
    for ep, n in rows:
        if out and total + n > max_frames:
            break
        out.add(ep)
        total += n
    return out


def _train_as_helper(
    cfg, url: str, train: list, val: list, init_state: dict | None, stop: threading.Event | None
) -> dict:
    """A rank other than 0: train beside rank 0 (DDP), then wait until it has written and
    registered the checkpoint; writes nothing itself."""
    from trainer.distributed import context

    w = cfg.model.window
    train_round(cfg, (FrameWindowDataset(url, train, w, image_hw=cfg.model.image_hw),
                      FrameWindowDataset(url, val, w, image_hw=cfg.model.image_hw)),
                init=init_state, stop=stop)  # fmt: skip
    context().barrier()
    return {"rank": context().rank, "round": None, "model_version": None}


def run_training(
    url: str,
    scale: str = "smoke",
    init: str = "none",
    out_dir: str = "data/models",
    role: str = "candidate",
    epochs: int | None = None,
    max_samples: int | None = None,
    max_frames: int | None = None,
    workers: int = 0,
    seed: int = 0,
    progress: bool = True,
    on_epoch: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
    model: MobcConfig | None = None,
    deployment: bool = True,
    trigger: str = "request",
    extra: dict | None = None,
    finalize: bool = True,
    round_id: int | None = None,
    mode: str = "finetune",
    bayes: dict | None = None,
    options: dict | None = None,
    fusion: dict | None = None,
    calibrate: bool = True,
) -> dict:
    """One round on the database at ``url``; ``role`` is 'candidate' (D_EH) or 'pi0' (D_Init).
    ``on_epoch`` and ``stop`` go to :func:`trainer.train.train_round` (a stopped round is
    marked aborted).

    ``init``: 'active' warm-starts from the database's active model (an error if there is
    none), 'none' starts from scratch, 'auto' warm-starts when there is an active model; any
    other model spec (a checkpoint path, a shipped name such as ``pi0``, a version id) warm-
    starts from that model, registered first if it is a file (:mod:`workflow.models`; into an
    empty registry it becomes pi_0).

    ``max_frames`` restricts the round to the oldest episodes holding at most that many frames
    (at least one episode), for data-size studies and the benchmark; ``workers`` is the number
    of DataLoader worker processes.

    ``model`` is the architecture of a model trained from scratch (default ``MobcConfig()``);
    a warm start keeps the parent's, and a different ``model`` is then an error.
    ``deployment=False`` leaves the supervised non-intervention frames (D_Dep) out of D_EH.
    ``trigger`` (capacity / bottleneck / request) and ``extra`` are recorded on the round.
    ``finalize=False`` leaves the round ``running`` after its candidate is registered, for a
    caller that still validates it (:mod:`workflow.rounds`); it then calls :func:`end_round`.
    ``round_id`` fills a round row that already exists (one queued over REST and claimed by
    the trainer worker) instead of adding one; its ``extra`` metrics are kept.

    ``mode``: 'finetune' (the default: gradient descent on every weight, warm-started as
    ``init`` says), 'full' (from scratch, whatever ``init`` says) or 'bayes' (the SGVB
    posterior update of the active model's last layers, ``trainer.bayes``; needs an active
    model; the checkpoint carries the posterior and the policy reports uncertainty).

    ``options`` are further :class:`trainer.train.TrainConfig` fields (``lr``, ``gamma_to``,
    ``iv_weight``, ``freeze_trunk``, ``batch_size``). A candidate's P_to is then calibrated
    on the held-out validation episodes (``calibrate``; ``trainer.calibration``) and the
    calibration, with ``fusion`` (a ``sim.hil.fusion.FusionConfig`` as JSON), goes into its
    manifest."""
    from trainer.distributed import context
    from trainer.train import MODES

    if mode not in MODES:
        raise TrainingError(f"mode must be one of {', '.join(MODES)}")
    ddp = context()
    if ddp.on and (mode == "bayes" or (options or {}).get("freeze_trunk")):
        raise TrainingError("distributed training trains the whole network (finetune or full); "
                            "heads-only and bayes rounds run in one process")  # fmt: skip
    if mode == "full":
        init = "none"
    elif mode == "bayes":
        if role == "pi0":
            raise TrainingError("mode 'bayes' updates an active model: pretrain pi_0 first")
        if init in ("none", "auto"):
            init = "active"
    if trigger not in ROUND_TRIGGER:
        raise TrainingError(f"trigger must be one of {', '.join(ROUND_TRIGGER)}")
    engine = open_database(url)
    episodes = None if max_frames is None else _oldest_episodes(engine, max_frames)
    if role == "pi0":
        refs = refs_of(d_init(engine))
        if episodes is not None:
            refs = [r for r in refs if r.episode_id in episodes]
        what = "D_Init"
    else:
        # Split by episode before balancing: validation is never computed on augmented copies.
        train, val = d_eh_split(engine, 0.2, seed, episodes=episodes, deployment=deployment)
        refs = train + val
        what = "D_EH"
    if not refs:
        raise TrainingError(f"{what} is empty in {url}: collect episodes first (hilobc collect)")
    if role == "pi0":
        train, val = split_by_episode(refs, 0.2, seed, episode_keys(engine))
    if not train or not val:
        raise TrainingError(
            f"{what} needs frames from at least two episodes for a train/validation split by episode"
        )
    # Every rank trains on rank 0's sets (frames recorded meanwhile do not split the ranks).
    train, val = ddp.broadcast((train, val))
    refs = train + val
    parent = None
    init_state = None
    model_cfg = model or MobcConfig()
    if init not in ("active", "none", "auto"):
        from workflow.models import ModelSpecError, register_model

        try:
            row = register_model(engine, init, url).record
        except ModelSpecError as e:
            raise TrainingError(f"--init {init}: {e}") from None
    elif init in ("active", "auto"):
        row = registry.active(engine)
    if init != "none":
        if row is None and init == "active":
            raise TrainingError(
                "--init active: the database has no active model (run hilobc pretrain)"
            )
        if row is not None:
            try:
                mobc, _ = load_checkpoint(row.checkpoint_path, expected_sha256=row.sha256)
            except CheckpointError as e:
                raise TrainingError(
                    f"the active model (version {row.id}) cannot be loaded: {e}"
                ) from None
            # Warm start keeps the active model's architecture.
            if model is not None and model != mobc.cfg:
                raise TrainingError(
                    f"the model options differ from the active model's (version {row.id}) "
                    "architecture; a warm start keeps it: drop them or use --init none"
                )
            init_state, parent, model_cfg = mobc.state_dict(), row.id, mobc.cfg
    cfg = TrainConfig(**({
        "model": model_cfg, "scale": scale, "seed": seed, "epochs": epochs,
        "max_samples": max_samples, "workers": workers, "mode": mode, "bayes": dict(bayes or {}),
    } | dict(options or {})))  # fmt: skip
    ep_ids = sorted({r.episode_id for r in refs})
    if model_cfg.route_targets:
        with engine.connect() as c:
            missing = c.execute(
                select(func.count())
                .select_from(Frame)
                .where(Frame.episode_id.in_(ep_ids), Frame.targets.is_(None))
            ).scalar_one()
        if missing:
            raise TrainingError(
                f"{missing} frames of {what} have no route target points (recorded before "
                "they were stored): re-collect, or train a model without them (--no-route-targets)"
            )
    with engine.connect() as c:
        statuses = dict(
            c.execute(
                select(Episode.status, func.count())
                .where(Episode.id.in_(ep_ids))
                .group_by(Episode.status)
            ).all()
        )
    snapshot = {
        "set": what,
        "deployment_negatives": sum(not r.act_label for r in refs),
        # Aborted/failed episodes' committed frames are valid corrective pairs (kept, counted
        # here so the round says so); they are never scored drives.
        "episode_status": statuses,
        "samples": len(refs),
        "train_samples": len(train),
        "val_samples": len(val),
        "episodes": sorted({r.episode_id for r in refs}),
        "max_frame_id": max(r.frame_id for r in refs),
    }

    owner = owner_token()

    def add_round(s):
        if round_id is not None:
            r = s.get(TrainingRound, round_id)
            r.status, r.owner, r.dataset_snapshot = "running", owner, snapshot
            r.metrics = {**(r.metrics or {}), "extra": {**(r.metrics or {}).get("extra", {}),
                                                        **(extra or {})}}  # fmt: skip
            return r.id
        r = TrainingRound(
            status="running",
            owner=owner,
            trigger=trigger,
            dataset_snapshot=snapshot,
            metrics={"extra": extra or {}},
        )
        s.add(r)
        s.flush()
        return r.id

    if not ddp.main:
        return _train_as_helper(cfg, url, train, val, init_state, stop)
    round_id = write_transaction(engine, add_round)
    try:
        w = cfg.model.window
        crossfit = None
        if cfg.calibration_folds and calibrate and role != "pi0":
            crossfit = _crossfit_sets(engine, url, train, cfg, seed)
        res = train_round(
            cfg,
            (
                FrameWindowDataset(url, train, w, image_hw=cfg.model.image_hw),
                FrameWindowDataset(url, val, w, image_hw=cfg.model.image_hw),
            ),
            init=init_state,
            progress=progress,
            on_epoch=on_epoch,
            stop=stop,
            crossfit=crossfit,
        )
        settings: dict = {}
        given = None
        if fusion:
            from dataclasses import replace

            from sim.hil.fusion import FusionConfig

            given = FusionConfig.from_json(fusion)
            # A tau_share in a manifest says "these thresholds were chosen under it": none is
            # claimed unless the choice below is made on held-out frames.
            settings["fusion"] = replace(given, tau_share=None).to_json()
        if calibrate and role != "pi0":
            from trainer.calibration import calibrate as fit_calibration
            from trainer.calibration import takeover_logits

            held = takeover_logits(
                res.model, FrameWindowDataset(url, val, w, image_hw=cfg.model.image_hw)
            )
            if res.crossfit is not None:
                from trainer.calibration import calibrate_crossfit

                cal, p_to_report = calibrate_crossfit(res.crossfit, held)
            else:
                cal, p_to_report = fit_calibration(held)
            settings["calibration"] = {"a": cal[0], "b": cal[1], "method": "platt"}
            if given is not None and given.tau_share is not None:
                from trainer.calibration import choose_gate

                chosen, p_to_report["gate"] = choose_gate(given, held, cal)
                settings["fusion"] = chosen.to_json()
            if init_state is not None:  # the parent on the same held-out frames, as served
                from trainer.calibration import auroc

                par = Mobc(model_cfg)
                par.load_state_dict(init_state)
                pl = takeover_logits(
                    par, FrameWindowDataset(url, val, w, image_hw=cfg.model.image_hw)
                )
                pa = auroc(pl["logits"], pl["labels"])
                p_to_report["parent_auroc"] = None if pa is None else round(pa, 4)
            res.metrics["p_to"] = p_to_report
            res.history[-1]["p_to"] = p_to_report
        path = Path(out_dir) / f"mobc-round{round_id}.safetensors"
        manifest = save_checkpoint(
            res.model,
            path,
            parent=parent,
            dataset=snapshot,
            metrics={"history": res.history, **res.metrics},
            posterior_std=res.posterior_std,
            head_covariance=getattr(res.model, "head_covariance", None),
            settings=settings,
        )

        def register(s):
            mv_id = registry.register_in(
                s,
                str(path.resolve()),
                manifest["sha256"],
                cfg.model.to_dict(),
                role=role,
                parent_id=parent,
                metrics={"final": res.history[-1], "best_val_da": res.metrics["best_val_da"]},
            )
            r = s.get(TrainingRound, round_id)
            r.model_version_id = mv_id
            if finalize:
                r.status, r.finished_at = "finished", datetime.now(UTC)
            r.metrics = {**(r.metrics or {}), "history": res.history}
            return mv_id

        mv_id = write_transaction(engine, register)
        ddp.barrier()  # the other ranks wait for the checkpoint to be written and registered
    except BaseException as e:
        # BaseException: Ctrl-C (KeyboardInterrupt) and SIGTERM (sim.jobs.JobStopped) end a
        # round as much as an error does; no round stays 'running' behind its process.
        stopped = isinstance(e, KeyboardInterrupt | SystemExit | JobStopped | RoundStopped)
        status = "aborted" if stopped else "failed"
        msg = str(e) if stopped else f"{type(e).__name__}: {e}"

        def fail(s):
            r = s.get(TrainingRound, round_id)
            r.status, r.error, r.finished_at = status, msg[:2000], datetime.now(UTC)

        write_transaction(engine, fail)
        raise
    return {
        "mode": mode,
        "bayes": res.metrics.get("bayes"),
        "round": round_id,
        "model_version": mv_id,
        "checkpoint": str(path),
        "history": res.history,
        "role": role,
        "dataset": snapshot,
        "p_to": res.metrics.get("p_to"),
    }
