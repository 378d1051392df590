"""Validation and the promotion rule of a round: a model beside the base agent, with no
supervisor, on the validation routes (:func:`validate`), and the paired decision against pi_opt
(:func:`promotion_decision`): mean paired dDS above ``SE_FACTOR`` standard errors and
``PROMOTION_MARGIN``, and IS not falling by more than ``IS_TOLERANCE``."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from storage import registry

if TYPE_CHECKING:
    from workflow.rounds import RoundsConfig

PROMOTION_MARGIN = 1.0
"""DS points (on the 0-100 scale) by which a candidate's mean paired gain must beat pi_opt."""
SE_FACTOR = 2.0
"""... and the mean paired gain must exceed this many of its standard errors."""
IS_TOLERANCE = 0.01
"""The candidate's mean validation IS may fall at most this much below pi_opt's."""


def policy_of(rec: registry.ModelRecord) -> tuple[str, dict]:
    return ("mobc", {"path": rec.checkpoint_path, "sha256": rec.sha256, "version": rec.id})


def validate(
    cfg: RoundsConfig,
    rec: registry.ModelRecord,
    ids: list[str],
    desc: str,
    on_route: Callable[[int, int, str], None] | None = None,
    on_row: Callable[[dict], None] | None = None,
) -> dict:
    """Base agent + the model (eq. 4), no supervisor, on the validation routes; fixed traffic
    seed, so two models are compared on the same traffic. ``on_route(done, total, route)``
    after each route (a live round's per-route progress), ``on_row`` with its scores (a
    prevalidation's, ``workflow.evaluations``)."""
    from tqdm import tqdm

    from sim.hil.evaluate import evaluate

    done = [0]

    def each(r: dict) -> None:
        bar.update(1)
        bar.set_postfix(ds=f"{r['ds']:.0f}")
        done[0] += 1
        if on_route is not None:
            on_route(done[0], len(ids), r["route"])
        if on_row is not None:
            on_row(r)

    with tqdm(total=len(ids), desc=desc, unit="route", file=sys.stderr) as bar:
        out = evaluate(
            ids, cfg.agent, seed=0, workers=cfg.workers, policy=policy_of(rec),
            progress=each, fusion=fusion_of(cfg),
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


def fusion_of(cfg: RoundsConfig):
    from sim.hil.fusion import FusionConfig

    return FusionConfig.from_json(cfg.fusion) if cfg.fusion else None


def promotion_decision(
    cand_val: dict, opt_val: dict, margin: float = PROMOTION_MARGIN,
    se_factor: float = SE_FACTOR, is_tolerance: float = IS_TOLERANCE,
) -> dict:  # fmt: skip
    """The paired rule (this module's docstring; step 4 of ``workflow.rounds``) on two :func:`validate` results: per route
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
