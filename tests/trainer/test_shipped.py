"""The pi_0 shipped in trainer/models/ loads, passes every checkpoint check, and drives beside
a base agent from a fresh clone with `--model pi0` (no database, no training)."""

import json

import pytest

from tests.server.helpers import cli
from trainer.agent import SHIPPED_DIR, resolve_model, shipped_models
from trainer.checkpoint import load_checkpoint


def test_pi0_is_shipped_and_passes_its_checks():
    assert "pi0" in shipped_models()
    ref = resolve_model("pi0")
    assert ref.path == str(SHIPPED_DIR / "pi0.safetensors")
    model, manifest = load_checkpoint(ref.path)
    assert model.cfg.route_targets and model.cfg.view_pool == "grid"
    # The manifest says what it was trained on (routes disjoint from the evaluation suite).
    assert manifest["dataset"]["set"] == "D_Init" and manifest["dataset"]["samples"] > 100_000
    assert (SHIPPED_DIR / "pi0.safetensors").stat().st_size < 10 * 2**20  # a few MB


def test_drive_with_the_shipped_pi0_beside_a_base_agent(capsys):
    p = cli(capsys, "drive", "--route", "tiny-00", "--agent", "weak", "--model", "pi0", "--json")
    out = json.loads(p.stdout)
    assert out["model"]["arbitration"] == "eq4" and out["model"]["path"].endswith("pi0.safetensors")
    assert out["p_to_mean"] is not None and out["steps"] > 0


@pytest.mark.parametrize("name", ["weak-opt", "medium-opt", "strong-opt"])
def test_opt_models_are_shipped_with_their_calibration_and_fusion(name):
    """weak-opt, medium-opt and strong-opt (issue "learn"): verified like pi_0, and each
    manifest chooses the steer-only gate and carries P_to's calibration and the commands that
    made it (each gate also hands back only when the base steers alike, as validated, and
    yields the steering to the base beside a car MOBC would steer toward)."""
    from trainer.agent import load_policy

    assert name in shipped_models()
    ref = resolve_model(name)
    _, manifest = load_checkpoint(ref.path)
    pol = load_policy(ref)
    assert pol.fusion is not None and pol.fusion.mode == "gate" and pol.fusion.steer_only
    assert pol.calibration == (manifest["calibration"]["a"], manifest["calibration"]["b"])
    assert manifest["parent"] is not None and manifest["shipped"]["made_by"]
    # All three were made under the gate that hands back when the base steers alike and
    # yields the steering beside a car (weak-opt session 24, medium-opt 25, strong-opt 21).
    assert pol.fusion.agree_steer == 0.25
    assert pol.fusion.side_yield == 0.1
