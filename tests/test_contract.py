"""One definition per concept (``sim.vocab``): the view order, the intervention kinds, the motion
fields, the route targets and the brake threshold. The database's and the export's schemas, the
frame records and the model are checked against it, and no module defines any of it again."""

import ast
from dataclasses import fields
from pathlib import Path

import pytest

from sim import vocab
from sim.vocab import INTERVENTIONS, MOTION_FIELDS, N_TARGETS, TARGET_DISTANCES, VIEWS
from sim.world.core import MotionState
from storage import export, models
from storage.frame import FrameRow, frame_columns
from trainer import model as mobc

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim", "storage", "trainer", "workflow", "webui", "server", "hilobc", "bench")
WORDS = {n for n in vars(vocab) if n.isupper()}
"""The vocabulary's names; other spellings of the same things are caught by the schema tests."""


def test_motion_fields():
    assert tuple(f.name for f in fields(MotionState)) == MOTION_FIELDS
    assert len(MOTION_FIELDS) == mobc.MOTION_DIM
    assert all(max(ix) < len(MOTION_FIELDS) for ix in mobc.MOTION_INPUTS.values())
    assert len(MotionState(*range(len(MOTION_FIELDS))).as_vector()) == len(MOTION_FIELDS)


def test_route_targets():
    assert N_TARGETS == len(TARGET_DISTANCES) == mobc.N_TARGETS
    names = {c.name for c in models.Frame.__table__.columns}
    assert {"targets", "a_mobc"} <= names and "targets" in export.FRAME_SCHEMA.names


def test_view_order_in_the_records_the_database_and_the_export():
    assert len(VIEWS) == mobc.N_VIEWS
    assert [f.name for f in fields(FrameRow) if f.name.startswith("img_")] == [
        f"img_{v}" for v in VIEWS
    ]
    assert [n for n in export.FRAME_SCHEMA.names if n.startswith("img_")] == [
        f"img_{v}" for v in VIEWS
    ]
    assert [c.name for c in models.Frame.__table__.columns if c.name.startswith("img_")] == [
        f"img_{v}" for v in VIEWS
    ]


def test_the_stored_frame_is_defined_once():
    """``FrameRow``'s fields are the table's columns (bar the id), in order, with the same kinds
    and nullability, and the export's columns (with the episode's after ``index``)."""
    import sqlalchemy as sa

    cols = frame_columns()
    table = [c for c in models.Frame.__table__.columns if c.name != "id"]
    assert [c.name for c in table] == [c.name for c in cols]
    sql = {"int": sa.Integer, "float": sa.Float, "str": (sa.String, sa.Text),
           "bytes": sa.LargeBinary, "vector": sa.JSON}  # fmt: skip
    for want, got in zip(cols, table, strict=True):
        assert isinstance(got.type, sql[want.kind]), (want, got.type)
        assert got.nullable == want.nullable, want
    frame_names = [n for n in export.FRAME_SCHEMA.names if n not in export._EPISODE_COLS]
    assert frame_names == [c.name for c in cols]
    row = FrameRow(episode_id=1, index=0, time=0.0, motion=(0.0,) * 12, a_base=(0, 0, 0),
                   a_human=None, a_exec=(0, 0, 0))  # fmt: skip
    assert list(row.to_row()) == [c.name for c in cols]


def test_intervention_kinds():
    from sim.hil.supervisors import Intervention
    from sim.world.control import Action

    for k in INTERVENTIONS[1:]:
        Intervention(k, Action(0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        Intervention("teleport", Action(0.0, 0.0, 0.0))


def definitions(root: Path = ROOT) -> list[str]:
    """Module-level assignments of a vocabulary name anywhere but ``sim/vocab.py``."""
    out = []
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            if p == root / "sim" / "vocab.py":
                continue
            for n in ast.parse(p.read_text()).body:
                targets = (
                    n.targets
                    if isinstance(n, ast.Assign)
                    else [n.target]
                    if isinstance(n, ast.AnnAssign)
                    else []
                )
                out += [f"{p.relative_to(root)}:{n.lineno}: {t.id}" for t in targets
                        if isinstance(t, ast.Name) and t.id in WORDS]  # fmt: skip
    return out


def test_no_module_defines_the_vocabulary_again(tmp_path):
    assert definitions() == []
    (tmp_path / "storage").mkdir()
    (tmp_path / "storage" / "models.py").write_text('VIEWS = ("left", "middle", "right")\n')
    assert definitions(tmp_path) == ["storage/models.py:1: VIEWS"]  # the check sees a copy
