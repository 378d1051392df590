"""How big a round is: its scales (smoke, ci, full), which routes each step drives (deployment,
validation, D_Init), and the 16 paired validation routes of the seed-4 suite."""

from __future__ import annotations

from dataclasses import dataclass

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
    # Two rounds for one base agent in about 40 minutes on a 2-core CPU (README: the loop
    # benchmark); 12 min before validation grew to 16 routes.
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
