"""How low can a calibrated P_to be on ordinary frames? How the takeover predictor's two
targets (issue "learn": AUROC >= 0.85 *and* mean calibrated P_to on ordinary frames < 0.05)
constrain each other, as a function of the share of positive frames (lead-up and
intervention) in the held-out deployment episodes, under a model of the scores (not a bound:
scores that are not binormal can do better or worse at the same AUROC).

A perfectly calibrated score is the posterior ``P(takeover | frame)``, so its mean over the
ordinary frames depends on the base rate as well as on how well the frames separate. Under the
equal-variance binormal model (the usual ROC model: scores ~ N(0, 1) on negatives and N(d, 1) on
positives, AUROC = Phi(d / sqrt 2)), the mean posterior on negatives is computed here by Monte
Carlo for each (share, AUROC). A measured round sits on this map by its held-out positive share
(``positives / frames`` of its P_to report) and its AUROC.

    python bench/p_to_floor.py [--shares 0.55,0.3,0.1] [--aurocs 0.85,0.904,0.95,0.99,0.999]
                               [--json results/p_to_floor.json]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from statistics import NormalDist

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def floor(auroc: float, share: float, n: int = 400_000, seed: int = 0) -> float:
    """Mean calibrated P_to on ordinary frames under the binormal model."""
    d = math.sqrt(2.0) * NormalDist().inv_cdf(auroc)
    x = np.random.default_rng(seed).normal(0.0, 1.0, n)  # negatives' scores
    lr = np.exp(d * x - d * d / 2.0)  # likelihood ratio f1 / f0 at x
    post = share * lr / (share * lr + (1.0 - share))
    return float(post.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shares", default="0.55,0.3,0.1")
    ap.add_argument("--aurocs", default="0.85,0.904,0.95,0.99,0.999")
    ap.add_argument("--json", default=str(ROOT / "results" / "p_to_floor.json"))
    args = ap.parse_args()
    shares = [float(s) for s in args.shares.split(",")]
    aurocs = [float(a) for a in args.aurocs.split(",")]
    for v in shares + aurocs:
        if not 0.0 < v < 1.0:
            raise SystemExit(f"shares and AUROCs must be in (0, 1), got {v}")
    rows = [{"share": s, **{f"{a:g}": round(floor(a, s), 4) for a in aurocs}} for s in shares]
    print("| positive share | " + " | ".join(f"AUROC {a:g}" for a in aurocs) + " |")
    print("| --- |" + " --- |" * len(aurocs))
    for r in rows:
        print(f"| {r['share']:g} | " + " | ".join(f"{r[f'{a:g}']:.3f}" for a in aurocs) + " |")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"model": "equal-variance binormal", "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
