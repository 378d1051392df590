"""P_to's calibration (trainer.calibration): Platt scaling repairs a miscalibrated head, the
figures are right on known inputs, and the policy applies a model's calibration."""

import numpy as np
import pytest

from trainer.calibration import apply, auroc, calibrate, calibration_of, ece, fit_platt


def _overconfident(n: int = 4000, seed: int = 0):
    rng = np.random.default_rng(seed)
    true_logit = rng.normal(-2.0, 1.5, n)
    y = (rng.random(n) < 1 / (1 + np.exp(-true_logit))).astype(float)
    return 3.0 * true_logit + 2.0, y  # a head that says 3x too much, biased up


def test_platt_recovers_a_known_miscalibration():
    logits, y = _overconfident()
    a, b = fit_platt(logits, y)
    assert a == pytest.approx(1 / 3, rel=0.15) and b == pytest.approx(-2 / 3, abs=0.3)
    raw, cal = ece(apply(logits, (1.0, 0.0)), y), ece(apply(logits, (a, b)), y)
    assert raw > 0.1 and cal < 0.03
    # A monotone map does not change the ranking.
    assert auroc(apply(logits, (a, b)), y) == pytest.approx(auroc(logits, y))


def test_figures_on_known_inputs():
    assert auroc(np.array([0.1, 0.2, 0.8, 0.9]), np.array([0, 0, 1, 1])) == 1.0
    assert auroc(np.array([0.9, 0.8, 0.2, 0.1]), np.array([0, 0, 1, 1])) == 0.0
    assert auroc(np.array([0.5, 0.6]), np.array([1, 1])) is None
    assert ece(np.array([0.3] * 10), np.array([1, 1, 1] + [0] * 7)) == pytest.approx(0.0)
    assert ece(np.array([0.9] * 10), np.zeros(10)) == pytest.approx(0.9)
    assert fit_platt(np.array([1.0, 2.0]), np.array([1, 1])) == (1.0, 0.0)  # one class


def test_calibrate_fits_on_half_the_episodes_and_reports_on_the_other():
    logits, y = _overconfident()
    eps = np.arange(len(y)) % 8
    cal, rep = calibrate({"logits": logits, "labels": y, "episodes": eps})
    assert rep["episodes"] == 8 and rep["fit_frames"] == len(y) // 2
    assert rep["ece"] < 0.05 < rep["ece_raw"] and rep["auroc"] > 0.75


def test_the_report_covers_every_held_out_episode_out_of_fold():
    """Three held-out episodes: the calibration is fitted on two, yet the figures cover all
    three, each half under the calibration fitted on the other (the parent's AUROC is on all
    three too, so the two compare like for like)."""
    from trainer.calibration import apply, figures, halves

    logits, y = _overconfident(3000, seed=3)
    eps = np.repeat([4, 7, 9], 1000)
    held = {"logits": logits, "labels": y, "episodes": eps}
    cal, rep = calibrate(held)
    assert rep["episodes"] == 3 and rep["fit_frames"] == 2000 and rep["frames"] == 3000
    fit, half = halves(held)
    assert cal == fit_platt(logits[fit], y[fit])  # the served calibration: the fit half's
    other = fit_platt(logits[half], y[half])
    p = np.where(half, apply(logits, cal), apply(logits, other))
    assert (
        rep["auroc"] == figures(p, y, y < 0.5)["auroc"] == pytest.approx(auroc(logits, y), abs=2e-3)
    )
    assert rep["ece"] == figures(p, y, y < 0.5)["ece"] < 0.05 < rep["ece_raw"]


def test_a_share_raises_the_gate_never_lowers_it():
    from sim.hil.fusion import FusionConfig
    from trainer.calibration import gate_for_share

    rng = np.random.default_rng(1)
    p = rng.beta(2, 5, 5000)  # ordinary frames' calibrated P_to, mean ~0.29
    g = FusionConfig("gate", tau_on=0.5, tau_off=0.3, tau_share=0.02)
    chosen = gate_for_share(g, p)
    assert 0.5 < chosen.tau_on < 1.0 and (p > chosen.tau_on).mean() <= 0.02
    assert (p > chosen.tau_on - 0.01).mean() > 0.02  # the smallest such threshold, not any
    assert chosen.tau_off == pytest.approx(chosen.tau_on - 0.2) and chosen.tau_share == 0.02
    # Ordinary frames far below 0.5 keep the given gate: a share is a ceiling, not a target.
    assert gate_for_share(g, p / 10) == g
    assert gate_for_share(g, np.zeros(0)) == g
    assert gate_for_share(FusionConfig("gate"), p) == FusionConfig("gate")  # no share asked


def test_the_gate_is_chosen_on_one_half_and_measured_on_the_other():
    from sim.hil.fusion import FusionConfig
    from trainer.calibration import choose_gate

    logits, y = _overconfident()
    eps = np.arange(len(y)) % 8
    held = {"logits": logits, "labels": y, "episodes": eps}
    cal, _ = calibrate(held)
    chosen, fig = choose_gate(FusionConfig("gate", tau_share=0.01), held, cal)
    p = apply(logits, cal)
    fit_neg = (eps % 2 == 0) & (y < 0.5)
    assert (p[fit_neg] > chosen.tau_on).mean() <= 0.01 and chosen.tau_on > 0.5
    rep = eps % 2 == 1
    assert fig["ordinary_above"] == pytest.approx((p[rep & (y < 0.5)] > chosen.tau_on).mean(),
                                                  abs=1e-4)  # fmt: skip
    assert fig["positive_above"] > fig["ordinary_above"]  # the head ranks: positives pass more
    assert fig["tau_on"] == pytest.approx(chosen.tau_on, abs=1e-4) and fig["tau_share"] == 0.01


def test_manifest_calibration_is_checked_and_applied(tmp_path):
    from trainer.agent import ModelRef, load_policy
    from trainer.checkpoint import save_checkpoint
    from trainer.model import Mobc, MobcConfig

    assert calibration_of({}) == (1.0, 0.0)
    with pytest.raises(ValueError):
        calibration_of({"calibration": {"a": -1.0, "b": 0.0}})
    with pytest.raises(ValueError):
        calibration_of({"calibration": {"a": "x"}})
    m = Mobc(MobcConfig())
    save_checkpoint(m, tmp_path / "raw.safetensors")
    save_checkpoint(m, tmp_path / "cal.safetensors",
                    settings={"calibration": {"a": 0.5, "b": -3.0},
                              "fusion": {"mode": "gate", "tau_on": 0.4, "tau_off": 0.2}})  # fmt: skip
    raw = load_policy(ModelRef(str(tmp_path / "raw.safetensors")))
    cal = load_policy(ModelRef(str(tmp_path / "cal.safetensors")))
    assert raw.fusion is None and cal.fusion.mode == "gate" and cal.fusion.tau_on == 0.4
    views = tuple(np.full((144, 256, 3), 90 + 40 * i, np.uint8) for i in range(3))
    motion = np.zeros(12, np.float32)
    targets = np.zeros(8, np.float32)
    _, p_raw, _ = raw.act_arrays(views, motion, targets)
    _, p_cal, _ = cal.act_arrays(views, motion, targets)
    logit = np.log(p_raw / (1 - p_raw))
    assert p_cal == pytest.approx(1 / (1 + np.exp(-(0.5 * logit - 3.0))), rel=1e-4)
