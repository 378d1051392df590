"""Online rounds (paper Algorithm 1), headless: deploy, aggregate, train, validate, promote.

One **round** of ``hilobc rounds`` (and, later, of the live server's trainer, which calls the
same functions):

1. **deploy** the current policy, base agent A + the active MOBC through eq. 4, on the
   *deployment* routes with a simulated supervisor, recording every frame
   (:func:`workflow.recording.collect_routes`); deployments repeat until a round trigger fires
   (:class:`RoundTrigger`; ``rounds`` uses the capacity trigger: N new intervention frames);
2. build D_EH (:mod:`storage.datasets`: D_Init, the interventions and the supervised frames
   without intervention) and train a **candidate** warm-started from the active model
   (:func:`workflow.training.run_training`);
3. **validate** the candidate, A + candidate with no supervisor, on the *validation* routes
   and compare its mean DS with pi_opt's (the active model; its validation DS is measured
   once, with the same routes and traffic seeds, and kept on its registry record);
4. **promote** it when it wins pair by pair (:func:`promotion_decision`): the mean over the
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
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime

from sqlalchemy import Engine, func, select, update

from storage import registry
from storage.engine import write_transaction
from storage.models import Episode, Frame, TrainingRound
from storage.schema import open_database
from trainer.model import MobcConfig

LIVE_SUPERVISOR = "human"
"""The supervisor of the live server's rounds: people at the dashboard deploy, not ``rounds``."""
PROMOTION_MARGIN = 1.0
"""DS points (on the 0-100 scale) by which a candidate's mean paired gain must beat pi_opt."""
SE_FACTOR = 2.0
"""... and the mean paired gain must exceed this many of its standard errors."""
IS_TOLERANCE = 0.01
"""The candidate's mean validation IS may fall at most this much below pi_opt's."""
VALIDATION_S4 = ",".join(
    [f"s4/long-{i:02d}" for i in range(4)]
    + [f"s4/short-{i:02d}" for i in range(6)]
    + [f"s4/tiny-{i:02d}" for i in range(6)]
)
"""16 validation routes of the seed-4 suite, 4 of them long (disjoint from deployment, D_Init and
evaluation): one collision moves a 4-route mean by 10 points; 16 paired routes can see a gain."""


@dataclass(frozen=True)
class RoundScale:
    """Sizes of one scale of the loop."""

    deploy: tuple[str, int]
    """(suite, seed) of the deployment routes."""
    validate: tuple[str, int]
    """(suite, seed) of the validation routes."""
    d_init: tuple[str, int]
    """(suite, seed) of the D_Init collected for pi_0 when the database is empty."""
    capacity: int
    """Default capacity trigger: new intervention frames that start a round."""
    max_deploys: int
    """Deployments per round at most; a round then trains on what it has (trigger 'request')."""
    train_scale: str
    epochs: int | None = None
    max_samples: int | None = None


SCALES = {
    # The CI variant: a few tiny routes and one short epoch; exercises every step, learns little.
    "ci": RoundScale(
        deploy=("s3/tiny-00,s3/tiny-01", 3),
        validate=("s4/tiny-00,s4/tiny-01", 4),
        d_init=("s1/tiny-00,s1/tiny-01,s1/tiny-02", 1),
        capacity=1,
        max_deploys=1,
        train_scale="smoke",
        epochs=1,
        max_samples=64,
    ),
    # Two rounds for one base agent in about 15 minutes on a 2-core CPU (README).
    "smoke": RoundScale(
        deploy=("smoke", 3),
        validate=(VALIDATION_S4, 4),
        d_init=("smoke", 1),
        capacity=300,
        max_deploys=2,
        train_scale="smoke",
    ),
    "full": RoundScale(
        deploy=("full", 3),
        validate=(VALIDATION_S4, 4),
        d_init=("full", 1),
        capacity=3000,
        max_deploys=2,
        train_scale="smoke",
        epochs=6,
        max_samples=16000,
    ),
}


def route_sets(scale: str) -> dict[str, list[str]]:
    """The deployment, validation and D_Init route ids of a scale (disjoint by seed from each
    other and from the seed-0 evaluation suite)."""
    from sim.hil.evaluate import resolve_suite

    sc = SCALES[scale]
    return {k: resolve_suite(*getattr(sc, k)) for k in ("deploy", "validate", "d_init")}


# -- triggers ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TriggerConfig:
    """When a round starts (spec section 1, step 5). Validated on construction."""

    capacity: int = 300
    """Capacity: this many intervention frames recorded since the last round."""
    window: int = 8
    """Bottleneck: episodes in the rolling window."""
    rate_rise: float = 0.05
    """Bottleneck: the rolling intervention rate (share of frames) exceeds the rate right
    after the last promotion by this much."""
    ds_drop: float = 10.0
    """Bottleneck: the rolling DS falls this many points below its value after the last
    promotion."""

    def __post_init__(self) -> None:
        if self.capacity < 1 or self.window < 1:
            raise ValueError("capacity and window must be >= 1")
        if not (0.0 < self.rate_rise <= 1.0) or not (0.0 < self.ds_drop <= 100.0):
            raise ValueError("rate_rise must be in (0, 1] and ds_drop in (0, 100]")


class RoundTrigger:
    """Decides when to train: capacity, bottleneck, or on request.

    ``observe(episode)`` feeds each deployment episode's result; ``request()`` asks for a
    round (thread-safe: the REST route and the dashboard only request, the loop consumes);
    ``fired(new_intervention_frames)`` returns the trigger that fires now, if any
    (request > capacity > bottleneck); ``rebase()`` after a promotion makes the next rolling
    window the new reference for the bottleneck."""

    def __init__(self, cfg: TriggerConfig | None = None) -> None:
        self.cfg = cfg or TriggerConfig()
        self._lock = threading.Lock()
        self._requested = False
        self._recent: deque[tuple[float, float]] = deque(maxlen=self.cfg.window)
        self._base: tuple[float, float] | None = None

    def request(self) -> None:
        with self._lock:
            self._requested = True

    def observe(self, ds: float, intervention_frames: int, frames: int) -> None:
        with self._lock:
            self._recent.append((ds, intervention_frames / max(frames, 1)))
            if self._base is None and len(self._recent) == self.cfg.window:
                self._base = self.rolling()

    def rolling(self) -> tuple[float, float]:
        """(mean DS, mean intervention rate) over the window."""
        if not self._recent:
            return (0.0, 0.0)
        n = len(self._recent)
        return (sum(r[0] for r in self._recent) / n, sum(r[1] for r in self._recent) / n)

    def rebase(self) -> None:
        with self._lock:
            self._recent.clear()
            self._base = None

    def fired(self, new_intervention_frames: int) -> str | None:
        with self._lock:
            if self._requested:
                self._requested = False
                return "request"
            if new_intervention_frames >= self.cfg.capacity:
                return "capacity"
            if self._base is not None and len(self._recent) == self.cfg.window:
                ds, rate = self.rolling()
                if (
                    rate > self._base[1] + self.cfg.rate_rise
                    or ds < self._base[0] - self.cfg.ds_drop
                ):
                    return "bottleneck"
            return None


# -- the loop ------------------------------------------------------------------------------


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
        from sim.agents import registered_agents
        from sim.hil.supervisors import PROFILES
        from trainer.train import MODES

        if self.mode not in MODES:
            raise ValueError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.scale not in SCALES:
            raise ValueError(f"unknown scale {self.scale!r}; use {', '.join(SCALES)}")
        if self.agent not in registered_agents() or self.agent in ("learned", "expert"):
            raise ValueError(
                f"--agent must be a base agent (random, greedy, weak, medium, strong), got {self.agent!r}"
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


def _iv_frames_after(engine: Engine, frame_id: int) -> int:
    with engine.connect() as c:
        return int(
            c.execute(
                select(func.count())
                .select_from(Frame)
                .where(Frame.id > frame_id, Frame.intervention != "none")
            ).scalar_one()
        )


def _max_frame_id(engine: Engine) -> int:
    with engine.connect() as c:
        return int(c.execute(select(func.max(Frame.id))).scalar_one() or 0)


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


def round_out(r: TrainingRound) -> dict:
    """A round as the API and the dashboard show it."""
    from sqlalchemy.orm import object_session

    from storage.lifecycle import queue_position

    m = r.metrics or {}
    hist = m.get("history") or []
    s = object_session(r)
    elapsed, eta = _timing(s, r)
    return {
        "id": r.id, "status": r.status, "trigger": r.trigger,
        "queue_position": queue_position(s, TrainingRound, r)
        if r.status == "queued" and s is not None else None,
        "phase": (m.get("progress") or {}).get("phase"), "progress": m.get("progress") or {},
        "losses": [{k: h.get(k) for k in ("epoch", "loss", "l_act", "l_to", "l_brk", "val_da")}
                   for h in hist],
        "summary": m.get("summary"), "model_version": r.model_version_id,
        "dataset": r.dataset_snapshot or {}, "cancel_requested": bool(m.get("cancel_requested")),
        "elapsed_s": elapsed, "eta_s": eta,
        "created_at": r.created_at.isoformat() if r.created_at else None,
        "finished_at": r.finished_at.isoformat() if r.finished_at else None, "error": r.error,
    }  # fmt: skip


def _timing(s: object, r: TrainingRound) -> tuple[float | None, float | None]:
    """A live round's elapsed time since its trainer started it, and the estimated time left
    [s]: from the epochs' pace while training (plus the validation routes at the last finished
    round's pace, when one is known), from the routes' pace while validating. None where
    nothing is known yet."""
    pr = (r.metrics or {}).get("progress") or {}
    start = pr.get("started")
    if not isinstance(start, (int, float)):
        return None, None
    end = pr.get("finished") if r.status != "running" else None
    now = float(end) if isinstance(end, (int, float)) else time.time()
    elapsed = round(max(0.0, now - start), 1)
    if r.status != "running":
        return elapsed, None
    in_phase = max(0.0, now - float(pr.get("phase_started") or start))
    if pr.get("phase") == "validating":
        driven, done, total = (int(pr.get(k) or 0) for k in
                               ("routes_driven", "routes_done", "routes_total"))  # fmt: skip
        if not driven or not total:
            return elapsed, None
        return elapsed, round(in_phase / driven * max(0, total - done), 1)
    ep, eps = pr.get("epoch"), pr.get("epochs")
    if pr.get("phase") != "training" or not ep or not eps:
        return elapsed, None
    train_left = in_phase / ep * max(0, eps - ep)
    route_s = None
    if s is not None:
        prev = s.scalars(select(TrainingRound.metrics).where(  # type: ignore[attr-defined]
            TrainingRound.status == "finished", TrainingRound.id < r.id)
            .order_by(TrainingRound.id.desc()).limit(5)).all()  # fmt: skip
        route_s = next((p["progress"]["route_s"] for p in prev
                        if (p or {}).get("progress", {}).get("route_s")), None)  # fmt: skip
    if route_s is None:
        return elapsed, None  # how long validation takes is not known yet
    n_val = len(route_sets(((r.metrics or {}).get("extra") or {}).get("live", {})
                           .get("scale", "smoke"))["validate"])  # fmt: skip
    return elapsed, round(train_left + 2 * n_val * float(route_s), 1)


def round_history(engine: Engine, limit: int = 30) -> list[dict]:
    """The latest finished rounds, oldest first, for charts: id, validation DS (candidate and
    the model it had to beat), validation DA, promoted, and the intervention rate of the
    supervised frames recorded since the round before (the share of frames a supervisor
    drove: it should fall as the model learns)."""
    from sqlalchemy import case

    with engine.connect() as c:
        rows = c.execute(
            select(TrainingRound.id, TrainingRound.metrics, TrainingRound.dataset_snapshot)
            .where(TrainingRound.status == "finished")
            .order_by(TrainingRound.id.desc())
            .limit(limit)
        ).all()[::-1]
        out, prev = [], 0
        for rid, metrics, snap in rows:
            upto = int((snap or {}).get("max_frame_id") or 0)
            n, iv = c.execute(
                select(
                    func.count(),
                    func.sum(case((Frame.intervention != "none", 1), else_=0)),
                )
                .select_from(Frame)
                .join(Episode)
                .where(Frame.id > prev, Frame.id <= upto, Episode.supervisor.is_not(None))
            ).one()
            sm = (metrics or {}).get("summary") or {}
            out.append({
                "id": rid, "val_ds": sm.get("val_ds"), "val_ds_opt": sm.get("val_ds_opt"),
                "val_da": sm.get("val_da"), "promoted": sm.get("promoted"),
                "intervention_rate": (int(iv or 0) / n) if n else None,
            })  # fmt: skip
            prev = max(prev, upto)
    return out


def _policy_of(rec: registry.ModelRecord) -> tuple[str, dict]:
    return ("mobc", {"path": rec.checkpoint_path, "sha256": rec.sha256, "version": rec.id})


def validate(
    cfg: RoundsConfig,
    rec: registry.ModelRecord,
    ids: list[str],
    desc: str,
    on_route: Callable[[int, int, str], None] | None = None,
) -> dict:
    """Base agent + the model (eq. 4), no supervisor, on the validation routes; fixed traffic
    seed, so two models are compared on the same traffic. ``on_route(done, total, route)``
    after each route (a live round's per-route progress)."""
    from tqdm import tqdm

    from sim.hil.evaluate import evaluate

    done = [0]

    def each(r: dict) -> None:
        bar.update(1)
        bar.set_postfix(ds=f"{r['ds']:.0f}")
        done[0] += 1
        if on_route is not None:
            on_route(done[0], len(ids), r["route"])

    with tqdm(total=len(ids), desc=desc, unit="route", file=sys.stderr) as bar:
        out = evaluate(
            ids, cfg.agent, seed=0, workers=cfg.workers, policy=_policy_of(rec),
            progress=each, fusion=_fusion_of(cfg),
        )  # fmt: skip
    rows = out["routes"]
    return {
        "ds": round(sum(r["ds"] for r in rows) / len(rows), 2),
        "rc": round(sum(r["rc"] for r in rows) / len(rows), 2),
        "is": round(sum(r["is"] for r in rows) / len(rows), 4),
        "routes": {r["route"]: r["ds"] for r in rows},
        "routes_is": {r["route"]: r["is"] for r in rows},
        "mobc_share": round(sum(r.get("mobc_share") or 0.0 for r in rows) / len(rows), 4),
        "groups": out["groups"],
    }


def _fusion_of(cfg: RoundsConfig):  # noqa: ANN202
    from sim.hil.fusion import FusionConfig

    return FusionConfig.from_json(cfg.fusion) if cfg.fusion else None


def promotion_decision(
    cand_val: dict, opt_val: dict, margin: float = PROMOTION_MARGIN,
    se_factor: float = SE_FACTOR, is_tolerance: float = IS_TOLERANCE,
) -> dict:  # fmt: skip
    """The paired rule (module docstring, step 4) on two :func:`validate` results: per route
    the candidate's DS minus pi_opt's, on routes both drove. Returns the decision with its
    figures: ``promoted``, ``delta_ds`` (mean), ``se`` (its standard error), ``delta_is``,
    ``routes`` and ``why``."""
    import math

    common = sorted(set(cand_val["routes"]) & set(opt_val["routes"]))
    if not common:
        return {"promoted": False, "delta_ds": None, "se": None, "delta_is": None, "routes": 0,
                "why": "no validation route in common"}  # fmt: skip
    d = [float(cand_val["routes"][r]) - float(opt_val["routes"][r]) for r in common]
    n = len(d)
    mean = sum(d) / n
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1)) if n > 1 else 0.0
    se = sd / math.sqrt(n)
    ci, oi = cand_val.get("routes_is"), opt_val.get("routes_is")
    if ci and oi and all(r in ci and r in oi for r in common):
        d_is = sum(float(ci[r]) - float(oi[r]) for r in common) / n
    else:
        d_is = float(cand_val.get("is", 0.0)) - float(opt_val.get("is", 0.0))
    wins = mean > se_factor * se and mean >= margin
    safe = d_is >= -is_tolerance
    why = (
        f"mean paired dDS {mean:+.2f} {'>' if mean > se_factor * se else '<='} {se_factor:g} x SE "
        f"{se:.2f}; {'>=' if mean >= margin else '<'} margin {margin:g}; dIS {d_is:+.3f} "
        f"{'>=' if safe else '<'} -{is_tolerance:g} over {n} routes"
    )
    return {"promoted": bool(wins and safe), "delta_ds": round(mean, 3), "se": round(se, 3),
            "delta_is": round(d_is, 4), "routes": n, "why": why}  # fmt: skip


def _val_key(cfg: RoundsConfig) -> str:
    return f"val:{cfg.agent}:{cfg.scale}"


def opt_validation(
    engine: Engine,
    cfg: RoundsConfig,
    ids: list[str],
    on_route: Callable[[int, int, str], None] | None = None,
) -> dict:
    """pi_opt's (the active model's) validation result with this base agent, measured once and
    kept in its registry metrics."""
    rec = registry.active(engine)
    assert rec is not None
    got = (rec.metrics or {}).get(_val_key(cfg))
    if got is not None and sorted(got["routes"]) == sorted(ids):
        return got
    got = validate(cfg, rec, ids, f"validate pi_opt (v{rec.id})", on_route)
    registry.update_metrics(engine, rec.id, {_val_key(cfg): got})
    return got


def ensure_pi0(engine: Engine, cfg: RoundsConfig, sets: dict[str, list[str]]) -> None:
    """Give an empty registry its pi_0: register ``init_model``, or collect D_Init and
    pretrain (as ``hilobc pretrain`` does)."""
    if registry.active(engine) is not None:
        return
    if cfg.init_model:
        from trainer.agent import resolve_model
        from trainer.checkpoint import load_checkpoint

        ref = resolve_model(cfg.init_model)
        net, manifest = load_checkpoint(ref.path, expected_sha256=ref.sha256)

        def reg(s):  # noqa: ANN001, ANN202
            return registry.register_in(
                s, ref.path, manifest["sha256"], net.cfg.to_dict(), role="pi0",
                metrics={"imported": cfg.init_model},
            )  # fmt: skip

        vid = write_transaction(engine, reg)
        _say(f"registered {cfg.init_model} as pi_0 (model version {vid}, active)")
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
        start_frame = _max_frame_id(engine)
        deploys: list[dict] = []
        fired = None
        # 1. Deploy until a trigger fires (at most max_deploys deployments).
        for d in range(sc.max_deploys):
            _say(f"round {k}/{cfg.rounds} · deploy {d + 1} · {cfg.agent} + MOBC v{opt.id} "
                 f"with {cfg.supervisor} supervisor on {len(sets['deploy'])} routes")  # fmt: skip
            res = collect_routes(
                cfg.url, sets["deploy"], cfg.agent, {}, _policy_of(opt), cfg.supervisor,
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
            fired = trigger.fired(_iv_frames_after(engine, start_frame))
            if fired is not None:
                break
        new_iv = _iv_frames_after(engine, start_frame)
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


def queue_round(engine: Engine, trigger: str, live: dict, only_one: bool = True) -> int:
    """Queue a round of the live server (``POST /api/training/rounds`` or a trigger) for the
    trainer worker; ``live`` holds what it trains for (``LiveServer.live_spec``): agent, scale,
    mode, margin, models_dir, se_factor, is_tolerance, train_options and fusion. With
    ``only_one`` (the live server's rule) it raises :class:`RoundBusy` while another round is
    queued or running; without, it only appends to the queue (several trainers drain it)."""
    from storage.models import ROUND_TRIGGER

    if trigger not in ROUND_TRIGGER:
        raise ValueError(f"trigger must be one of {', '.join(ROUND_TRIGGER)}")

    def add(s):  # noqa: ANN001, ANN202
        # One round at a time, checked in the transaction that queues it (REST, the dashboard
        # and the triggers all come through here).
        busy = s.execute(select(TrainingRound.id, TrainingRound.status, TrainingRound.trigger)
                         .where(TrainingRound.status.in_(("queued", "running"))).limit(1)
                         ).first()  # fmt: skip
        if only_one and busy is not None:
            # A user's request goes before an automatic round that no trainer has claimed yet:
            # that one is cancelled (the request trains on the same frames and more). The
            # status guard loses the race to a trainer's claim cleanly.
            superseded = trigger == "request" and busy.trigger != "request" and s.execute(
                update(TrainingRound)
                .where(TrainingRound.id == busy.id, TrainingRound.status == "queued")
                .values(status="cancelled", finished_at=datetime.now(UTC),
                        error="superseded by a requested round")).rowcount == 1  # fmt: skip
            if not superseded:
                raise RoundBusy(f"round {busy.id} is already {busy.status}")
        r = TrainingRound(status="queued", trigger=trigger, metrics={"extra": {"live": live},
                          "progress": {"phase": "queued"}})  # fmt: skip
        s.add(r)
        s.flush()
        return r.id

    return write_transaction(engine, add)


class RoundBusy(RuntimeError):
    """A live round was asked for while another is queued or running."""


def round_progress(engine: Engine, round_id: int, progress: dict) -> None:
    """Merge ``progress`` (phase, epoch, epochs, loss) into a round's metrics."""

    def upd(s):  # noqa: ANN001, ANN202
        r = s.get(TrainingRound, round_id)
        m = dict(r.metrics or {})
        m["progress"] = {**m.get("progress", {}), **progress}
        r.metrics = m

    write_transaction(engine, upd)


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
        cfg = RoundsConfig(
            url=url, agent=live.get("agent", "weak"), supervisor=LIVE_SUPERVISOR, rounds=1,
            scale=live.get("scale", "smoke"), margin=float(live.get("margin", PROMOTION_MARGIN)),
            out_dir=live.get("models_dir", "data/models"), workers=1,
            mode=live.get("mode", "finetune"),
            se_factor=float(live.get("se_factor", SE_FACTOR)),
            is_tolerance=float(live.get("is_tolerance", IS_TOLERANCE)),
            train_options=dict(live.get("train_options") or {}), fusion=live.get("fusion"),
        )  # fmt: skip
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
        round_progress(engine, round_id, {"phase": "training", "epoch": 0, "started": t0,
                                          "phase_started": t0})  # fmt: skip

        def on_epoch(h: dict) -> None:
            round_progress(engine, round_id, {
                "phase": "training", "epoch": h.get("epoch"), "epochs": h.get("epochs"),
                "loss": h.get("loss"), "val_da": h.get("val_da"),
            })  # fmt: skip

        out = run_training(
            url, scale=sc.train_scale, init="active", out_dir=cfg.out_dir, role="candidate",
            epochs=sc.epochs, max_samples=sc.max_samples, trigger=row.trigger,
            extra={"loop": cfg.key, "mode": cfg.mode}, finalize=False, stop=stop,
            round_id=round_id, on_epoch=on_epoch, progress=False, mode=cfg.mode,
            options=cfg.train_options, fusion=cfg.fusion,
        )  # fmt: skip
        val_ids = route_sets(cfg.scale)["validate"]
        t_val = time.time()
        round_progress(engine, round_id, {"phase": "validating", "phase_started": t_val,
                                          "routes_total": 2 * len(val_ids), "routes_done": 0,
                                          "validation": {}})  # fmt: skip
        per: dict[str, dict[str, int]] = {}

        def on_route(who: str, done: int, total: int, route: str) -> None:
            per[who] = {"done": done, "total": total}
            round_progress(engine, round_id, {
                # pi_opt's result may be kept from an earlier round: its routes count as done.
                "routes_done": sum(v["done"] for v in per.values())
                + (total if who == "candidate" and "pi_opt" not in per else 0),
                "routes_driven": sum(v["done"] for v in per.values()),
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
        if (m or {}).get("cancel_requested"):
            from workflow.training import end_round

            end_round(engine, round_id, "cancelled", error="cancelled on request")
        else:
            _end_failed(engine, round_id, e)
        if isinstance(e, Exception):
            _say(f"round {round_id} failed: {type(e).__name__}: {e}")
            return None
        raise
    finally:
        engine.dispose()


__all__ = [
    "PROMOTION_MARGIN",
    "RoundBusy",
    "SCALES",
    "RoundTrigger",
    "RoundsConfig",
    "TriggerConfig",
    "finished_rounds",
    "route_sets",
    "run_rounds",
]
