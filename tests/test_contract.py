"""One definition per concept: the frame's motion fields, the view order and the intervention
kinds live in one place (``sim``); every copy elsewhere (storage imports nothing of ours, so it
mirrors them) is pinned here."""

from dataclasses import fields

from sim.hil.episode import INTERVENTIONS
from sim.sensors.cameras import CAMERA_NAMES
from sim.world.core import MOTION_FIELDS, MotionState
from storage import datasets, export, models
from storage.writer import FrameRow
from trainer import model as mobc


def test_motion_fields():
    assert tuple(f.name for f in fields(MotionState)) == MOTION_FIELDS
    assert datasets.MOTION_FIELDS == MOTION_FIELDS
    assert len(MOTION_FIELDS) == mobc.MOTION_DIM
    assert all(max(ix) < len(MOTION_FIELDS) for ix in mobc.MOTION_INPUTS.values())


def test_route_targets():
    from sim.road.plan import TARGET_DISTANCES

    assert models.N_TARGETS == len(TARGET_DISTANCES) == mobc.N_TARGETS
    names = {c.name for c in models.Frame.__table__.columns}
    assert {"targets", "a_mobc"} <= names and "targets" in export.FRAME_SCHEMA.names


def test_view_order():
    assert models.VIEWS == CAMERA_NAMES and len(CAMERA_NAMES) == mobc.N_VIEWS
    names = {f.name for f in fields(FrameRow)}
    assert all(f"img_{v}" in names for v in CAMERA_NAMES)
    assert [n for n in export.FRAME_SCHEMA.names if n.startswith("img_")] == [
        f"img_{v}" for v in CAMERA_NAMES
    ]
    assert [c.name for c in models.Frame.__table__.columns if c.name.startswith("img_")] == [
        f"img_{v}" for v in CAMERA_NAMES
    ]


def test_intervention_kinds():
    assert models.INTERVENTIONS == INTERVENTIONS
    import pytest

    from sim.hil.supervisors import Intervention
    from sim.world.control import Action

    for k in INTERVENTIONS[1:]:
        Intervention(k, Action(0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        Intervention("teleport", Action(0.0, 0.0, 0.0))
