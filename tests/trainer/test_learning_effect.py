"""The effect, not only the mechanics (issue "learn"): a round's candidate ranks held-out
lead-up and intervention frames above ordinary ones better than its parent (the shipped pi_0,
whose takeover head never saw a positive) does, on episodes it was not trained on."""

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

ROUTES = [f"s3/tiny-{i:02d}" for i in range(8)]


@pytest.fixture(scope="module")
def weak_drives(tmp_path_factory):
    """pi_0 registered, and weak supervised on 8 tiny routes."""
    from storage import registry
    from storage.engine import write_transaction
    from storage.schema import open_database
    from trainer.agent import resolve_model
    from trainer.checkpoint import load_checkpoint
    from workflow.recording import record_route

    tmp = tmp_path_factory.mktemp("effect")
    url = f"sqlite:///{tmp / 'fx.db'}"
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
    return url


def test_a_candidates_p_to_separates_held_out_takeovers_better_than_its_parent(
    weak_drives, tmp_path
):
    from trainer.checkpoint import load_checkpoint
    from workflow.training import run_training

    url = weak_drives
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


def test_a_cross_fitted_calibration_is_fitted_out_of_fold_and_still_separates(
    weak_drives, tmp_path
):
    """``calibration_folds``: the served calibration comes from out-of-fold logits of the
    training episodes (every one of them scored by heads that did not train on it), and both
    those and the held-out frames rank takeovers above ordinary frames."""
    from storage.datasets import d_eh_split
    from storage.schema import open_database
    from trainer.checkpoint import load_checkpoint
    from workflow.training import run_training

    train, val = d_eh_split(open_database(weak_drives, create=False), 0.2, 0)
    n_train = len({r.episode_id for r in train if r.to_label})
    out = run_training(
        weak_drives, init="active", out_dir=str(tmp_path), progress=False,
        options={"freeze_trunk": True, "epochs": 20, "max_samples": 3000, "calibration_folds": 3},
    )  # fmt: skip
    p = out["p_to"]
    c = p["crossfit"]
    assert c["folds"] == 3 and c["episodes"] == n_train >= 3
    assert p["fit_frames"] == c["frames"] > p["frames"] > p["positives"] > 20
    assert c["auroc"] > 0.65 and p["auroc"] > 0.7, p
    assert p["auroc"] > p["parent_auroc"] + 0.1, p
    _, manifest = load_checkpoint(out["checkpoint"])
    assert manifest["calibration"]["a"] > 0
    assert [round(manifest["calibration"][k], 5) for k in "ab"] == p["calibration"]
    assert manifest["metrics"]["crossfit_s"] > 0
