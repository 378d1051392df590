"""Is the IS a base + MOBC loses an effect of driving further? IS over the stretch the base drove.

Issue "learn" asks for IS(base + pi_opt) >= IS(base) - 0.02 on the long routes. A base that
leaves its route early (weak and medium end most long routes in a route deviation) meets less
traffic than one that finishes, and IS multiplies a penalty per infraction however far the car
got. This compares like with like: for each route, the base + model's infractions that happened
within the share of the route the base alone completed (its RC; an infraction's place on the
route is its position projected on the route's plan), against the base alone's.

    python bench/is_exposure.py --agent weak --model weak-opt [--suite long] [--workers 2]
    python bench/is_exposure.py --agent weak --base-json B.json --model-json M.json

``--base-json`` / ``--model-json`` reuse saved ``sim.hil.evaluate.evaluate`` outputs (as
``hilobc eval --json`` writes them); otherwise both are driven here. Prints a table and writes
``results/is_exposure_<agent>.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _evaluate(agent: str, suite: str, workers: int, model: str | None) -> dict:
    from sim.hil.evaluate import evaluate, resolve_suite

    policy = None
    if model is not None:
        from trainer.agent import resolve_model

        ref = resolve_model(model, None)
        policy = ("mobc", {"path": ref.path, "sha256": ref.sha256, "version": ref.version})
    return evaluate(resolve_suite(suite, 0), agent, seed=0, workers=workers, policy=policy)


def compare(base: dict, model: dict) -> dict:
    """Per route and in all: IS and penalised infractions of the base, of the base + model,
    and of the base + model within the base's completed share of the route."""
    from sim.road.routes import get_route
    from sim.world.scoring import PENALTY

    by_model = {r["route"]: r for r in model["routes"]}
    rows = []
    for b in base["routes"]:
        m = by_model[b["route"]]
        plan = get_route(b["route"]).plan
        length = float(plan.s[-1])
        same, is_same = 0, 1.0
        for inf in m["infractions"]:
            if inf["type"] in PENALTY:
                s, _ = plan.locate(np.array([inf["x"], inf["y"]]))
                if s / length <= b["rc"] / 100.0 + 1e-9:
                    same, is_same = same + 1, is_same * PENALTY[inf["type"]]
        rows.append({
            "route": b["route"], "length_m": round(length, 1),
            "rc_base": b["rc"], "rc_model": m["rc"], "is_base": b["is"], "is_model": m["is"],
            "is_model_on_base_stretch": round(is_same, 4),
            "infractions_base": sum(i["type"] in PENALTY for i in b["infractions"]),
            "infractions_model": sum(i["type"] in PENALTY for i in m["infractions"]),
            "infractions_model_on_base_stretch": same,
        })  # fmt: skip
    km_b = sum(r["rc_base"] / 100 * r["length_m"] for r in rows) / 1000
    km_m = sum(r["rc_model"] / 100 * r["length_m"] for r in rows) / 1000
    inf_b = sum(r["infractions_base"] for r in rows)
    inf_m = sum(r["infractions_model"] for r in rows)
    return {
        "routes": rows,
        "is_base": round(float(np.mean([r["is_base"] for r in rows])), 4),
        "is_model": round(float(np.mean([r["is_model"] for r in rows])), 4),
        "is_model_on_base_stretch": round(float(np.mean(
            [r["is_model_on_base_stretch"] for r in rows])), 4),  # fmt: skip
        "km_base": round(km_b, 2), "km_model": round(km_m, 2),
        "infractions_base": inf_b, "infractions_model": inf_m,
        "infractions_model_on_base_stretch": sum(r["infractions_model_on_base_stretch"]
                                                 for r in rows),
        "per_km_base": round(inf_b / km_b, 3) if km_b else None,
        "per_km_model": round(inf_m / km_m, 3) if km_m else None,
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agent", default="weak")
    ap.add_argument(
        "--model", default=None, help="the model beside the base (shipped name or path)"
    )
    ap.add_argument("--suite", default="long")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--base-json", default=None)
    ap.add_argument("--model-json", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.model_json is None and args.model is None:
        ap.error("give --model (to drive it here) or --model-json")
    load = lambda p: json.loads(Path(p).read_text())  # noqa: E731
    base = load(args.base_json) if args.base_json else _evaluate(
        args.agent, args.suite, args.workers, None)  # fmt: skip
    model = load(args.model_json) if args.model_json else _evaluate(
        args.agent, args.suite, args.workers, args.model)  # fmt: skip
    out = {"agent": args.agent, "model": args.model, "suite": args.suite, **compare(base, model)}
    path = Path(args.out or ROOT / "results" / f"is_exposure_{args.agent}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"| {args.agent}, {len(out['routes'])} routes | IS | penalised infractions | km driven "
          "| per km |\n| --- | --- | --- | --- | --- |")  # fmt: skip
    print(f"| alone | {out['is_base']:.3f} | {out['infractions_base']} | {out['km_base']} "
          f"| {out['per_km_base']} |")  # fmt: skip
    print(f"| + model | {out['is_model']:.3f} | {out['infractions_model']} | {out['km_model']} "
          f"| {out['per_km_model']} |")  # fmt: skip
    print(f"| + model, on the stretch the base drove | {out['is_model_on_base_stretch']:.3f} "
          f"| {out['infractions_model_on_base_stretch']} | {out['km_base']} | |")  # fmt: skip
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
