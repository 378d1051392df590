"""Online rounds (paper Algorithm 1), headless: deploy, aggregate, train, validate, promote.

One **round** of ``hilobc rounds`` (and of the live server's trainer, :func:`run_queued_round`,
which calls the same functions):

1. **deploy** the current policy, base agent A + the active MOBC through eq. 4, on the
   *deployment* routes with a simulated supervisor, recording every frame
   (:func:`workflow.recording.collect_routes`); deployments repeat until a round trigger fires
   (:class:`workflow.round_queue.RoundTrigger`; ``rounds`` uses the capacity trigger: N new intervention frames);
2. build D_EH (:mod:`storage.datasets`: D_Init, the interventions and the supervised frames
   without intervention) and train a **candidate** warm-started from the active model
   (:func:`workflow.training.run_training`);
3. **validate** the candidate, A + candidate with no supervisor, on the *validation* routes
   and compare its mean DS with pi_opt's (the active model; its validation DS is measured
   once, with the same routes and traffic seeds, and kept on its registry record);
4. **promote** it when it wins pair by pair (:func:`workflow.validation.promotion_decision`): the mean over the
   validation routes of the candidate's DS minus pi_opt's on the same route and traffic exceeds
   ``se_factor`` (2) standard errors of that mean and ``margin`` DS points, and the mean IS does
   not fall by more than ``is_tolerance`` (0.01); otherwise it is marked ``rejected`` and pi_opt
   keeps driving;
5. record the round: trigger, frames used, losses, DA, validation DS of both, promoted or not.

**Routes** (``sim.hil.evaluate``): D_Init comes from the seed-1 suite, deployments from seed 3,
validation from seed 4; the seed-0 suite is the evaluation suite (``bench/loop_gain.py``,
``hilobc eval``) and nothing here ever drives it.

**Resuming.** A round's row stays ``running`` until step 5. A round killed mid-way is marked
``failed`` at the next start (:func:`storage.lifecycle.recover`); its candidate, if it got that
far, stays a candidate and is never served. ``rounds`` counts the rounds already finished for
the same agent, supervisor and scale, and goes on after the last one.

**From an empty database** ``rounds`` first collects D_Init and pretrains pi_0 (what
``hilobc pretrain`` does), or registers a given checkpoint (``--init-model``, e.g. the
shipped ``pi0``) as pi_0.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sqlalchemy import Engine, select

from storage import registry
from storage.models import TrainingRound
from storage.schema import open_database
from trainer.model import MobcConfig
from workflow.round_queue import (
    LOSS_FIELDS,
    RoundTrigger,
    TriggerConfig,
    iv_frames_after,
    max_frame_id,
    round_progress,
)
from workflow.scales import SCALES, route_sets
from workflow.validation import (
    IS_TOLERANCE,
    PROMOTION_MARGIN,
    SE_FACTOR,
    policy_of,
    promotion_decision,
    validate,
)

LIVE_SUPERVISOR = "human"
"""The supervisor of the live server's rounds: people at the dashboard deploy, not ``rounds``."""


def live_validation_workers(cores: int | None = None) -> int:
    """How many validation routes a live round drives at a time on a machine with ``cores``
    (default: this one's): two where there are two cores or more, else one. The routes run in
    the trainer's processes at its lower priority, so the 15 Hz loop keeps its share: on 2
    cores, with two validation routes at a time, it held a median 15.0 Hz with 0.1 % of its
    ticks overrunning (``bench/live_round.py``, docs/measured.md)."""
    if cores is None:
        cores = os.cpu_count() or 1
    return 2 if cores >= 2 else 1


@dataclass(frozen=True)
class RoundsConfig:
    """What ``hilobc rounds`` runs. Validated on construction."""

    url: str
    agent: str
    supervisor: str
    rounds: int
    scale: str = "smoke"
    budget: int | None = None
    """Cap on the supervisor's intervention frames per deployment (whole collection)."""
    capacity: int | None = None
    """Override the scale's capacity trigger."""
    margin: float = PROMOTION_MARGIN
    workers: int = 2
    init_model: str | None = None
    """Checkpoint to register as pi_0 when the registry is empty (a path or a shipped name)."""
    model: MobcConfig | None = None
    """Architecture of a pi_0 trained here (default ``MobcConfig()``)."""
    out_dir: str = "data/models"
    train_workers: int = 0
    extra: dict = field(default_factory=dict)
    mode: str = "finetune"
    """How a round updates pi_opt: 'finetune', 'full' or 'bayes' (``workflow.training``)."""
    se_factor: float = SE_FACTOR
    is_tolerance: float = IS_TOLERANCE
    train_options: dict = field(default_factory=dict)
    """Further ``trainer.train.TrainConfig`` fields for the rounds' training (``lr``,
    ``gamma_to``, ``iv_weight``, ``freeze_trunk``)."""
    fusion: dict | None = None
    """The arbitration the candidates are validated and served with
    (``sim.hil.fusion.FusionConfig`` as JSON; None: eq. 4). Stored in each manifest."""

    def __post_init__(self) -> None:
        from sim.agents.base import base_policies
        from sim.hil.supervisors import PROFILES
        from trainer.train import MODES

        if self.mode not in MODES:
            raise ValueError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.scale not in SCALES:
            raise ValueError(f"unknown scale {self.scale!r}; use {', '.join(SCALES)}")
        if self.agent not in base_policies():
            raise ValueError(
                f"--agent must be a base agent ({', '.join(base_policies())}), got {self.agent!r}"
            )
        if self.supervisor not in PROFILES and self.supervisor != LIVE_SUPERVISOR:
            raise ValueError(
                f"unknown supervisor {self.supervisor!r}; known: {', '.join(PROFILES)}"
            )
        if not 1 <= self.rounds <= 1000:
            raise ValueError("--rounds must be in 1..1000")
        if self.budget is not None and self.budget < 0:
            raise ValueError("--budget must be >= 0")
        if self.capacity is not None and self.capacity < 1:
            raise ValueError("--capacity must be >= 1")
        if not 0.0 <= self.margin <= 100.0:
            raise ValueError("--margin must be in [0, 100] DS points")
        if not (0.0 <= self.se_factor <= 10.0 and 0.0 <= self.is_tolerance <= 1.0):
            raise ValueError("--se-factor must be in [0, 10] and --is-tolerance in [0, 1]")
        if self.fusion is not None:
            from sim.hil.fusion import FusionConfig

            FusionConfig.from_json(self.fusion)  # refuses bad settings here, not mid-round
        from trainer.train import TrainConfig

        TrainConfig(**self.train_options)

    @property
    def key(self) -> dict:
        """What identifies this loop among the rounds of a database (resume)."""
        return {"agent": self.agent, "supervisor": self.supervisor, "scale": self.scale}


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def finished_rounds(engine: Engine, key: dict) -> list[dict]:
    """The finished online rounds of the loop ``key`` (agent, supervisor, scale), oldest
    first: each round's id and summary."""
    with engine.connect() as c:
        rows = c.execute(
            select(TrainingRound.id, TrainingRound.metrics)
            .where(TrainingRound.status == "finished")
            .order_by(TrainingRound.id)
        ).all()
    out = []
    for rid, metrics in rows:
        loop = ((metrics or {}).get("extra") or {}).get("loop") or {}
        if all(loop.get(k) == v for k, v in key.items()):
            out.append({"id": rid, **(metrics or {}).get("summary", {})})
    return out


def _val_key(cfg: RoundsConfig) -> str:
    """Where a model's validation result is kept in its registry metrics: per base agent,
    scale and arbitration (a result under another fusion is another measurement)."""
    key = f"val:{cfg.agent}:{cfg.scale}"
    if cfg.fusion:
        fusion = dict(cfg.fusion)
        if fusion.get("steer_only") and fusion.get("brake_safe"):
            # Since session 28 this pair lets MOBC's brake count (before, brake_safe did nothing
            # under steer_only): a result kept under the old rule is another measurement.
            fusion["arbitration"] = 2
        key += ":" + json.dumps(fusion, sort_keys=True, separators=(",", ":"))
    return key


def cached_validation(rec: registry.ModelRecord, cfg: RoundsConfig, ids: list[str]) -> dict | None:
    """``rec``'s kept validation result on the routes ``ids`` under ``cfg``, or None."""
    got = (rec.metrics or {}).get(_val_key(cfg))
    return got if got is not None and sorted(got["routes"]) == sorted(ids) else None


def _validation_drives(engine: Engine, opt_id: int, cfg: RoundsConfig, ids: list[str]) -> int:
    """The drives a round's validation makes: the candidate's routes, and pi_opt's unless its
    result is kept (from an earlier round, or measured ahead while the supervisor drove)."""
    return len(ids) * (1 if cached_validation(registry.get(engine, opt_id), cfg, ids) else 2)


def opt_validation(
    engine: Engine,
    cfg: RoundsConfig,
    ids: list[str],
    on_route: Callable[[int, int, str], None] | None = None,
    rec: registry.ModelRecord | None = None,
    on_row: Callable[[dict], None] | None = None,
) -> dict:
    """pi_opt's (the active model's, or ``rec``'s) validation result with this base agent,
    measured once and kept in its registry metrics: a round reuses it, and the live server has
    it measured ahead of the first round (``workflow.evaluations.queue_prevalidation``)."""
    rec = rec or registry.active(engine)
    assert rec is not None
    got = cached_validation(rec, cfg, ids)
    if got is not None:
        return got
    got = validate(cfg, rec, ids, f"validate pi_opt (v{rec.id})", on_route, on_row=on_row)
    registry.update_metrics(engine, rec.id, {_val_key(cfg): got})
    return got


def ensure_pi0(engine: Engine, cfg: RoundsConfig, sets: dict[str, list[str]]) -> None:
    """Give an empty registry its pi_0: register ``init_model``, or collect D_Init and
    pretrain (as ``hilobc pretrain`` does)."""
    if registry.active(engine) is not None:
        return
    if cfg.init_model:
        from workflow.models import register_model

        rec = register_model(engine, cfg.init_model, cfg.url).record
        if registry.active(engine) is None:
            registry.promote(engine, rec.id, reason="pi0")
        _say(f"registered {cfg.init_model} as pi_0 (model version {rec.id}, active)")
        return
    from storage.datasets import d_init
    from workflow.recording import collect_routes
    from workflow.training import PRETRAIN_NOISE, run_training

    if not d_init(engine):
        _say(f"no model and no D_Init: collecting expert drives on {len(sets['d_init'])} routes")
        collect_routes(
            cfg.url, sets["d_init"], "expert", {}, None, None, SCALES[cfg.scale].d_init[1],
            cfg.workers, noise=PRETRAIN_NOISE, desc="collect D_Init",
        )  # fmt: skip
    sc = SCALES[cfg.scale]
    _say("pretraining pi_0 on D_Init")
    out = run_training(
        cfg.url, scale=sc.train_scale, init="none", out_dir=cfg.out_dir, role="pi0",
        epochs=sc.epochs, max_samples=sc.max_samples, workers=cfg.train_workers,
        model=cfg.model, extra={"pi0_for": cfg.key},
    )  # fmt: skip
    _say(f"pi_0: model version {out['model_version']} (active)")


def _end_failed(engine: Engine, rid: int, e: BaseException) -> None:
    from sim.jobs import JobStopped
    from trainer.train import RoundStopped
    from workflow.training import end_round

    stopped = isinstance(e, KeyboardInterrupt | SystemExit | JobStopped | RoundStopped)
    end_round(
        engine, rid, "aborted" if stopped else "failed",
        error=str(e) if stopped else f"{type(e).__name__}: {e}",
    )  # fmt: skip


def settle_candidate(
    engine: Engine, rid: int, cand_id: int, cand_val: dict, opt_val: dict, cfg: RoundsConfig
) -> dict:
    """Step 4, given both validation results (:func:`validate`: ``ds`` and per-route DS and
    IS): promote candidate ``cand_id`` (it becomes active, so it is served) when it wins by
    :func:`promotion_decision`, or mark it ``rejected`` (pi_opt stays active). Returns the
    decision."""
    decision = promotion_decision(cand_val, opt_val, cfg.margin, cfg.se_factor, cfg.is_tolerance)
    promoted = decision["promoted"]
    if promoted:
        registry.promote(engine, cand_id, reason=f"round {rid}")
    else:
        registry.set_status(engine, cand_id, "rejected")
    return decision


def conclude_round(
    engine: Engine,
    cfg: RoundsConfig,
    out: dict,
    opt: registry.ModelRecord,
    val_ids: list[str],
    k: int,
    why: str,
    stop: threading.Event | None = None,
    on_route: Callable[[str, int, int, str], None] | None = None,
) -> dict:
    """Steps 3-4 of a round whose candidate ``out`` (:func:`workflow.training.run_training`) is
    trained: validate it against pi_opt ``opt`` on ``val_ids`` (same routes, same traffic),
    promote it when it wins by ``cfg.margin`` or mark it rejected; the round's summary. Shared
    by ``hilobc rounds`` and the live server's trainer. ``on_route(who, done, total, route)``
    after each validation route, ``who`` being 'pi_opt' or 'candidate'."""

    def report(who: str) -> Callable[[int, int, str], None] | None:
        return None if on_route is None else lambda d, n, r: on_route(who, d, n, r)

    rid, cand_id = out["round"], out["model_version"]
    _say(f"round {k} · validate candidate v{cand_id} against pi_opt v{opt.id}")
    opt_val = opt_validation(engine, cfg, val_ids, report("pi_opt"))
    cand = registry.get(engine, cand_id)
    cand_val = validate(cfg, cand, val_ids, f"validate candidate (v{cand_id})", report("candidate"))
    registry.update_metrics(engine, cand_id, {_val_key(cfg): cand_val})
    if stop is not None and stop.is_set():
        # Cancelled (or stopped) while validating: nothing is promoted.
        from trainer.train import RoundStopped

        registry.set_status(engine, cand_id, "rejected")
        raise RoundStopped("stopped before promotion")
    decision = settle_candidate(engine, rid, cand_id, cand_val, opt_val, cfg)
    promoted = decision["promoted"]
    last = out["history"][-1]
    return {
        "round": k, "round_id": rid, "trigger": why, "candidate": cand_id,
        "parent": opt.id, "promoted": promoted, "active": cand_id if promoted else opt.id,
        "val_ds": cand_val["ds"], "val_ds_opt": opt_val["ds"], "margin": cfg.margin,
        "val_da": last.get("val_da"), "loss": last["loss"], "l_act": last["l_act"],
        "l_to": last["l_to"], "val_p_to_intervention": last.get("val_p_to_intervention"),
        "val_p_to_other": last.get("val_p_to_other"),
        "samples": out["dataset"]["samples"],
        "deployment_negatives": out["dataset"].get("deployment_negatives"),
        "delta_ds": decision["delta_ds"], "delta_ds_se": decision["se"],
        "delta_is": decision["delta_is"], "why": decision["why"],
        "val_is": cand_val.get("is"), "val_is_opt": opt_val.get("is"),
        "val_mobc_share": cand_val.get("mobc_share"), "p_to": out.get("p_to"),
        "val_routes": cand_val.get("routes"), "val_routes_opt": opt_val.get("routes"),
    }  # fmt: skip


def run_rounds(
    cfg: RoundsConfig,
    on_round: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
) -> list[dict]:
    """Run the loop until ``cfg.rounds`` rounds of it are finished in the database (see the
    module docstring); returns the summary of each round run now."""
    from workflow.recording import collect_routes
    from workflow.training import end_round, run_training

    if cfg.supervisor == LIVE_SUPERVISOR:
        raise ValueError("hilobc rounds deploys with a simulated supervisor; the live server's "
                         "rounds are run by its trainer worker")  # fmt: skip
    engine = open_database(cfg.url)
    sc = SCALES[cfg.scale]
    sets = route_sets(cfg.scale)
    trigger = RoundTrigger(TriggerConfig(capacity=cfg.capacity or sc.capacity))
    ensure_pi0(engine, cfg, sets)
    done = finished_rounds(engine, cfg.key)
    if done:
        _say(f"resuming: {len(done)} round(s) of this loop already finished")
    summaries: list[dict] = []
    for k in range(len(done) + 1, cfg.rounds + 1):
        if stop is not None and stop.is_set():
            break
        opt = registry.active(engine)
        assert opt is not None
        start_frame = max_frame_id(engine)
        deploys: list[dict] = []
        fired = None
        # 1. Deploy until a trigger fires (at most max_deploys deployments).
        for d in range(sc.max_deploys):
            _say(f"round {k}/{cfg.rounds} · deploy {d + 1} · {cfg.agent} + MOBC v{opt.id} "
                 f"with {cfg.supervisor} supervisor on {len(sets['deploy'])} routes")  # fmt: skip
            res = collect_routes(
                cfg.url, sets["deploy"], cfg.agent, {}, policy_of(opt), cfg.supervisor,
                seed=1000 * k + d, workers=cfg.workers, desc=f"round {k} deploy",
                budget=cfg.budget,
            )  # fmt: skip
            frames = sum(r["frames_written"] for r in res)
            iv = sum(r["interventions"]["frames"] for r in res)
            for r in res:
                trigger.observe(r["ds"], r["interventions"]["frames"], max(r["steps"], 1))
            deploys.append({
                "episodes": len(res), "frames": frames, "intervention_frames": iv,
                "intervention_rate": round(iv / max(frames, 1), 4),
                "ds": round(sum(r["ds"] for r in res) / max(len(res), 1), 2),
            })  # fmt: skip
            fired = trigger.fired(iv_frames_after(engine, start_frame))
            if fired is not None:
                break
        new_iv = iv_frames_after(engine, start_frame)
        why = fired or "request"
        _say(f"round {k}/{cfg.rounds} · train · trigger {why} ({new_iv} new intervention frames)")
        # 2. Train a candidate, warm-started from pi_opt.
        extra = {"loop": {**cfg.key, "round": k}, "deployments": deploys}
        out = run_training(
            cfg.url, scale=sc.train_scale, init="active", out_dir=cfg.out_dir, role="candidate",
            epochs=sc.epochs, max_samples=sc.max_samples, workers=cfg.train_workers,
            trigger=why, extra={**extra, "mode": cfg.mode}, finalize=False, stop=stop,
            mode=cfg.mode, options=cfg.train_options, fusion=cfg.fusion,
        )  # fmt: skip
        rid, cand_id = out["round"], out["model_version"]
        try:
            summary = conclude_round(engine, cfg, out, opt, sets["validate"], k, why)
            summary.update(deployments=deploys, new_intervention_frames=new_iv)
            end_round(engine, rid, "finished", {"summary": summary})
        except BaseException as e:
            _end_failed(engine, rid, e)
            raise
        promoted, cand_val, opt_val = summary["promoted"], summary["val_ds"], summary["val_ds_opt"]
        if promoted:
            trigger.rebase()
        verdict = "promoted" if promoted else "kept pi_opt"
        _say(
            f"round {k}/{cfg.rounds} · done: candidate v{cand_id} val DS {cand_val:.1f} vs "
            f"pi_opt v{opt.id} {opt_val:.1f} -> {verdict}"
        )
        summaries.append(summary)
        if on_round is not None:
            on_round(dict(summary))
    return summaries


def live_rounds_config(url: str, live: dict) -> RoundsConfig:
    """The :class:`RoundsConfig` of a live round from what the server queued it with
    (``server.live.LiveServer.live_spec``: agent, scale, promotion rule, fusion, workers)."""
    return RoundsConfig(
        url=url, agent=live.get("agent", "weak"), supervisor=LIVE_SUPERVISOR, rounds=1,
        scale=live.get("scale", "smoke"), margin=float(live.get("margin", PROMOTION_MARGIN)),
        out_dir=live.get("models_dir", "data/models"),
        workers=int(live.get("validation_workers") or live_validation_workers()),
        mode=live.get("mode", "finetune"),
        se_factor=float(live.get("se_factor", SE_FACTOR)),
        is_tolerance=float(live.get("is_tolerance", IS_TOLERANCE)),
        train_options=dict(live.get("train_options") or {}), fusion=live.get("fusion"),
    )  # fmt: skip


def run_queued_round(url: str, round_id: int, stop: threading.Event) -> dict | None:
    """The trainer worker's job (``trainer.worker``): one round of the live loop, claimed from
    the queue. The deployments are what the live server recorded (people supervising); then the
    same steps as ``hilobc rounds``: D_EH, a candidate warm-started from pi_opt (with the
    server's ``HILOBC_ROUND_*`` training options and fusion), validation against pi_opt,
    promotion by the paired rule. Progress and the outcome go on the round's row."""
    from workflow.training import run_training

    engine = open_database(url)
    with engine.connect() as c:
        row = c.execute(
            select(TrainingRound.trigger, TrainingRound.metrics).where(TrainingRound.id == round_id)
        ).one()
    live = ((row.metrics or {}).get("extra") or {}).get("live") or {}
    try:
        cfg = live_rounds_config(url, live)
        opt = registry.active(engine)
        if opt is None:
            raise RuntimeError("no active model to warm-start from (the server registers pi_0)")
        sc = SCALES[cfg.scale]
        from trainer.distributed import context

        if not context().main:
            # A helper rank of a distributed trainer: it trains beside rank 0 and writes
            # nothing; rank 0 records, validates and decides.
            with contextlib.suppress(Exception):  # rank 0 records how the round ended
                run_training(
                    url, scale=sc.train_scale, init="active", out_dir=cfg.out_dir,
                    role="candidate", epochs=sc.epochs, max_samples=sc.max_samples,
                    trigger=row.trigger, finalize=False, stop=stop, round_id=round_id,
                    progress=False, mode=cfg.mode, options=cfg.train_options, fusion=cfg.fusion,
                )  # fmt: skip
            return None
        t0 = time.time()
        val_ids = route_sets(cfg.scale)["validate"]
        drives = _validation_drives(engine, opt.id, cfg, val_ids)  # for the ETA
        round_progress(engine, round_id, {"phase": "training", "epoch": 0, "started": t0,
                                          "phase_started": t0, "val_drives": drives})  # fmt: skip

        losses: list[dict] = []

        def on_epoch(h: dict) -> None:
            losses.append({k: h.get(k) for k in LOSS_FIELDS})
            round_progress(engine, round_id, {
                "phase": "training", "epoch": h.get("epoch"), "epochs": h.get("epochs"),
                "epoch_ended": time.time(), "loss": h.get("loss"), "val_da": h.get("val_da"),
                "losses": list(losses),
            })  # fmt: skip

        out = run_training(
            url, scale=sc.train_scale, init="active", out_dir=cfg.out_dir, role="candidate",
            epochs=sc.epochs, max_samples=sc.max_samples, trigger=row.trigger,
            extra={"loop": cfg.key, "mode": cfg.mode}, finalize=False, stop=stop,
            round_id=round_id, on_epoch=on_epoch, progress=False, mode=cfg.mode,
            options=cfg.train_options, fusion=cfg.fusion,
        )  # fmt: skip
        t_val = time.time()
        drives = _validation_drives(engine, opt.id, cfg, val_ids)  # kept since training began?
        round_progress(engine, round_id, {"phase": "validating", "phase_started": t_val,
                                          "routes_total": drives, "routes_done": 0,
                                          "val_drives": drives, "validation": {}})  # fmt: skip
        per: dict[str, dict[str, int]] = {}

        def on_route(who: str, done: int, total: int, route: str) -> None:
            per[who] = {"done": done, "total": total}
            n = sum(v["done"] for v in per.values())
            round_progress(engine, round_id, {
                "routes_done": n, "routes_driven": n,
                "route": f"{who} {route}", "validation": dict(per)})  # fmt: skip

        summary = conclude_round(
            engine, cfg, out, opt, val_ids, round_id, row.trigger, stop, on_route
        )
        from workflow.training import end_round

        driven = sum(v["done"] for v in per.values())
        round_progress(engine, round_id, {"phase": "done", "finished": time.time()})
        if driven:  # what the next round's ETA expects of its validation [s per route]
            round_progress(engine, round_id, {"route_s": round((time.time() - t_val) / driven, 2)})
        end_round(engine, round_id, "finished", {"summary": summary})
        return summary
    except BaseException as e:
        with engine.connect() as c:
            m = c.execute(
                select(TrainingRound.metrics).where(TrainingRound.id == round_id)
            ).scalar_one()
        cancelled = bool((m or {}).get("cancel_requested"))
        if cancelled:
            from workflow.training import end_round

            end_round(engine, round_id, "cancelled", error="cancelled on request")
        else:
            _end_failed(engine, round_id, e)
        if isinstance(e, Exception):
            # The console says what the API says: a cancel is not a failure.
            _say(f"round {round_id} cancelled on request ({e})" if cancelled
                 else f"round {round_id} failed: {type(e).__name__}: {e}")  # fmt: skip
            return None
        raise
    finally:
        engine.dispose()
