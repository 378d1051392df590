"""P_to as a calibrated takeover predictor: Platt scaling and the figures that judge it.

* **Platt scaling** (:func:`fit_platt`): ``p = sigmoid(a * logit + b)``, fitted by logistic
  regression (scikit-learn) of the held-out labels on the takeover head's logits. Temperature
  scaling is the special case ``b = 0``. Fitted on *held-out deployment episodes*, never on the
  frames the head was trained on, whose logits are over-confident.
* **AUROC** of the positives (lead-up and intervention frames) against ordinary frames: does P_to
  rank the frames where a supervisor steps in above the others (0.5 = chance)?
* **ECE**, the expected calibration error over ``bins`` equal-width bins: does a P_to of 0.3 mean
  a takeover 30 % of the time?
* The mean calibrated P_to on ordinary frames: how much authority eq. 4 hands MOBC where nobody
  needed it.
* **The gate's thresholds for a share** (:func:`gate_for_share`): with a ``tau_share`` (see
  ``sim.hil.fusion``), ``tau_on`` is raised to the calibrated P_to that at most that share of the
  held-out ordinary frames exceed.

The calibration is stored in the model's manifest (:data:`MANIFEST_KEY`) and applied by
``trainer.policy.MobcPolicy`` wherever P_to is used.
"""

from __future__ import annotations

import math

import numpy as np

MANIFEST_KEY = "calibration"
IDENTITY = (1.0, 0.0)


def fit_platt(logits: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """``(a, b)`` of Platt scaling from held-out ``logits`` and 0/1 ``labels``; the identity
    when the held-out set has one class only (nothing to calibrate against)."""
    from sklearn.linear_model import LogisticRegression

    x = np.asarray(logits, np.float64).reshape(-1, 1)
    y = np.asarray(labels).astype(int).ravel()
    if len(x) != len(y):
        raise ValueError("logits and labels differ in length")
    if len(np.unique(y)) < 2 or not np.isfinite(x).all():
        return IDENTITY
    lr = LogisticRegression(C=1e4, max_iter=1000)  # almost unregularised: two parameters
    lr.fit(x, y)
    a, b = float(lr.coef_[0, 0]), float(lr.intercept_[0])
    if not (math.isfinite(a) and math.isfinite(b)) or a <= 0:
        return IDENTITY  # a head that ranks backwards is not rescued by flipping it
    return a, b


def apply(logits: np.ndarray, cal: tuple[float, float]) -> np.ndarray:
    z = cal[0] * np.asarray(logits, np.float64) + cal[1]
    return 1.0 / (1.0 + np.exp(-z))


def auroc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve (None with one class only)."""
    from sklearn.metrics import roc_auc_score

    y = np.asarray(labels).astype(int).ravel()
    if len(np.unique(y)) < 2:
        return None
    return float(roc_auc_score(y, np.asarray(scores, np.float64).ravel()))


def ece(probs: np.ndarray, labels: np.ndarray, bins: int = 10) -> float | None:
    """Expected calibration error: the frame-weighted mean |mean P - rate| over bins."""
    p = np.asarray(probs, np.float64).ravel()
    y = np.asarray(labels, np.float64).ravel()
    if len(p) == 0:
        return None
    idx = np.minimum((p * bins).astype(int), bins - 1)
    err = 0.0
    for k in range(bins):
        m = idx == k
        if m.any():
            err += m.sum() * abs(p[m].mean() - y[m].mean())
    return float(err / len(p))


def report(logits: np.ndarray, labels: np.ndarray, ordinary: np.ndarray,
           cal: tuple[float, float]) -> dict:  # fmt: skip
    """The figures of issue "learn" on held-out frames: ``labels`` 1 for lead-up and
    intervention frames, ``ordinary`` marks the frames far from any takeover (the rest of the
    negatives are the margin frames, in no set)."""
    out = figures(apply(logits, cal), labels, ordinary)
    keep = np.asarray(ordinary, bool) | (np.asarray(labels).astype(int) == 1)
    out["ece_raw"] = _r(ece(apply(logits, IDENTITY)[keep], np.asarray(labels).astype(int)[keep]))
    out["calibration"] = [round(cal[0], 5), round(cal[1], 5)]
    return out


def figures(p: np.ndarray, labels: np.ndarray, ordinary: np.ndarray) -> dict:
    """:func:`report`'s figures on calibrated probabilities ``p``."""
    y = np.asarray(labels).astype(int)
    o = np.asarray(ordinary, bool)
    keep = o | (y == 1)
    return {
        "frames": int(keep.sum()),
        "positives": int((y[keep] == 1).sum()),
        "auroc": _r(auroc(p[keep], y[keep])),
        "ece": _r(ece(p[keep], y[keep])),
        "p_to_ordinary": _r(float(p[o].mean()) if o.any() else None),
        "p_to_positive": _r(float(p[y == 1].mean()) if (y == 1).any() else None),
    }


def _r(v: float | None) -> float | None:
    return None if v is None else round(v, 4)


def calibration_of(manifest: dict) -> tuple[float, float]:
    """The manifest's Platt scaling, checked (identity when it has none)."""
    c = manifest.get(MANIFEST_KEY)
    if not c:
        return IDENTITY
    try:
        a, b = float(c["a"]), float(c["b"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(
            f"manifest calibration {c!r} is not {{'a': number, 'b': number}}"
        ) from None
    if not (math.isfinite(a) and math.isfinite(b)) or a <= 0:
        raise ValueError(f"manifest calibration must have finite a > 0 and b, got {c!r}")
    return a, b


def gate_for_share(fusion, p_ordinary: np.ndarray):
    """``fusion`` with its thresholds chosen, for a gate with a ``tau_share``: ``tau_on`` becomes
    the larger of the given one and the smallest calibrated P_to that at most ``tau_share`` of
    ``p_ordinary`` exceed; ``tau_off`` keeps its distance below it. Never lowers ``tau_on``: the
    share is a ceiling on MOBC's unneeded authority, not a target. Unchanged without a share or
    without ordinary frames."""
    from dataclasses import replace

    p = np.asarray(p_ordinary, np.float64).ravel()
    if fusion.mode != "gate" or fusion.tau_share is None or len(p) == 0:
        return fusion
    q = float(np.quantile(p, 1.0 - fusion.tau_share, method="higher"))
    on = min(1.0, max(fusion.tau_on, q))
    return replace(fusion, tau_on=on, tau_off=max(0.0, on - (fusion.tau_on - fusion.tau_off)))


__all__ = ["MANIFEST_KEY", "apply", "auroc", "calibrate", "calibrate_crossfit", "calibration_of",
           "choose_gate", "ece", "figures", "fit_platt", "gate_for_share", "report"]  # fmt: skip


def takeover_logits(model, dataset, max_samples: int | None = 4000, batch_size: int = 32) -> dict:
    """The takeover head's logits on the P_to frames (``to_mask``) of ``dataset``
    (``trainer.dataset.FrameWindowDataset``), with their labels and episodes, as numpy."""
    import torch
    from torch.utils.data import DataLoader, Subset

    n = len(dataset) if max_samples is None else min(len(dataset), max_samples)
    idx = np.linspace(0, len(dataset) - 1, n).astype(int).tolist() if n else []
    logits, labels, eps = [], [], []
    model.eval()
    with torch.inference_mode():
        for b in DataLoader(Subset(dataset, idx), batch_size=batch_size):
            keep = (
                b["to_mask"] > 0.5 if "to_mask" in b else torch.ones(len(b["action"]), dtype=bool)
            )
            if not keep.any():
                continue
            out = model.predict(b["images"][keep], b["motion"][keep], b["targets"][keep])
            logits.append(out["to_logit"].float().numpy())
            labels.append(b["intervention"][keep].numpy())
            eps.append(b["episode"][keep].numpy())
    if not logits:
        return {"logits": np.zeros(0), "labels": np.zeros(0), "episodes": np.zeros(0, int)}
    return {"logits": np.concatenate(logits), "labels": np.concatenate(labels),
            "episodes": np.concatenate(eps)}  # fmt: skip


def halves(held: dict) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the held-out frames to fit on (every other episode) and to report on (the
    rest; the same frames when there is one episode only)."""
    eps = np.unique(held["episodes"])
    fit = np.isin(held["episodes"], eps[0::2])
    return fit, (np.isin(held["episodes"], eps[1::2]) if len(eps) > 1 else fit)


def choose_gate(fusion, held: dict, cal: tuple[float, float]):
    """``(fusion, figures)``: :func:`gate_for_share` on the ordinary frames of the calibration's
    fit half of ``held``; the figures (shares of ordinary and of positive frames above the
    chosen ``tau_on``) are measured on the report half, frames the choice did not see."""
    fit, rep = halves(held)
    p = apply(held["logits"], cal)
    pos = held["labels"] >= 0.5
    chosen = gate_for_share(fusion, p[fit & ~pos])

    def above(m: np.ndarray) -> float | None:
        return _r(float((p[m] > chosen.tau_on).mean())) if m.any() else None

    return chosen, {"tau_share": fusion.tau_share, "tau_on": round(chosen.tau_on, 4),
                    "tau_off": round(chosen.tau_off, 4), "ordinary_above": above(rep & ~pos),
                    "positive_above": above(rep & pos)}  # fmt: skip


def calibrate(held: dict) -> tuple[tuple[float, float], dict]:
    """Platt scaling fitted on half of the held-out episodes (the calibration served), and the
    figures cross-fitted: each half is reported under the calibration fitted on the *other*
    half, and the two are pooled, so every held-out episode is reported on, out of fold (with
    one episode only, both halves are that episode): ``(calibration, report)``.

    Why pooled: with three held-out episodes the report half is one episode (two runs of the
    same strong round reported AUROC 0.65 and 0.38 on one episode each, session 21), and the
    parent's AUROC is measured on all the held-out frames, as the candidate's now is."""
    fit, rep = halves(held)
    eps = np.unique(held["episodes"])
    logits, y = held["logits"], held["labels"]
    cal = fit_platt(logits[fit], y[fit])
    out = report(logits[rep], y[rep], y[rep] < 0.5, cal)
    if len(eps) > 1:  # the fit half under the report half's calibration, pooled with it
        p = np.where(rep, apply(logits, cal), apply(logits, fit_platt(logits[rep], y[rep])))
        out.update(figures(p, y, y < 0.5))
        out["ece_raw"] = figures(apply(logits, IDENTITY), y, y < 0.5)["ece"]
    out["fit_frames"] = int(fit.sum())
    out["episodes"] = int(len(eps))
    return cal, out


def calibrate_crossfit(oof: dict, held: dict) -> tuple[tuple[float, float], dict]:
    """Platt scaling fitted on the out-of-fold logits of the training episodes
    (``trainer.heads.cross_fit``), reported on every held-out frame, which neither the fit
    nor the heads saw: ``(calibration, report)``, the report's ``crossfit`` holding the
    out-of-fold figures (AUROC over all of them, and per fold).

    Why: a round holds out a fifth of its episodes, 3 to 8 at smoke scale, and half of them
    fitted the calibration, so which episodes were held out decided whether a candidate could
    take control at all (strong's held-out AUROC ranged 0.35 to 0.90 on one round's drives,
    and one fit on 4 episodes was nearly flat: docs/measured.md, session 26)."""
    cal = fit_platt(oof["logits"], oof["labels"])
    y = held["labels"]
    out = report(held["logits"], y, y < 0.5, cal) if len(y) else {}
    per = {}
    for f in np.unique(oof["fold"]):
        m = oof["fold"] == f
        per[int(f)] = _r(auroc(oof["logits"][m], oof["labels"][m]))
    out["crossfit"] = {
        "frames": int(len(oof["labels"])),
        "positives": int((oof["labels"] >= 0.5).sum()),
        "episodes": int(len(np.unique(oof["episodes"]))),
        "folds": int(len(per)),
        "auroc": _r(auroc(oof["logits"], oof["labels"])),
        "auroc_per_fold": per,
    }
    out["fit_frames"] = int(len(oof["labels"]))
    out["episodes"] = int(len(np.unique(held["episodes"]))) if len(y) else 0
    return cal, out
