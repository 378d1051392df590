"""The effect, not only the mechanics (issue "learn"): a round's candidate ranks held-out
lead-up and intervention frames above ordinary ones better than its parent (the shipped pi_0,
whose takeover head never saw a positive) does, on episodes it was not trained on."""

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

ROUTES = [f"s3/tiny-{i:02d}" for i in range(8)]


def test_a_candidates_p_to_separates_held_out_takeovers_better_than_its_parent(tmp_path):
    from storage import registry
    from storage.engine import write_transaction
    from storage.schema import open_database
    from trainer.agent import resolve_model
    from trainer.checkpoint import load_checkpoint
    from workflow.recording import record_route
    from workflow.training import run_training

    url = f"sqlite:///{tmp_path / 'fx.db'}"
    e = open_database(url)
    ref = resolve_model("pi0")
    net, man = load_checkpoint(ref.path)
    write_transaction(e, lambda s: registry.register_in(
        s, ref.path, man["sha256"], net.cfg.to_dict(), role="pi0"))  # fmt: skip
    iv = 0
    for rid in ROUTES:  # weak misses most instructions: the supervisor steps in on most routes
        iv += record_route(e, rid, "weak", supervisor="experienced", cameras=True)[
            "interventions"]["frames"]  # fmt: skip
    assert iv > 100
    out = run_training(
        url, init="active", out_dir=str(tmp_path), progress=False,
        options={"freeze_trunk": True, "epochs": 20, "max_samples": 3000},
        fusion={"mode": "gate", "tau_share": 0.05},
    )  # fmt: skip
    p = out["p_to"]
    assert p["positives"] > 20 and p["frames"] > p["positives"]
    assert p["auroc"] is not None and p["parent_auroc"] is not None
    assert p["auroc"] > 0.7, p
    assert p["auroc"] > p["parent_auroc"] + 0.1, p
    # The calibration went into the manifest, and the served policy applies it.
    _, manifest = load_checkpoint(out["checkpoint"])
    assert manifest["calibration"]["a"] > 0
    # The gate's thresholds were chosen on the held-out frames under the share, and ship.
    g, f = p["gate"], manifest["fusion"]
    assert (
        f["tau_share"] == 0.05
        and f["tau_on"] >= 0.5
        and f["tau_on"] == pytest.approx(g["tau_on"], abs=1e-4)
    )
    assert g["positive_above"] is not None and g["ordinary_above"] is not None
