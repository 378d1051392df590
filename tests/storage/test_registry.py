"""The model registry: one active version, promotion, roll back through history, lineage."""

from __future__ import annotations

import pytest

from storage import registry
from storage.engine import write_transaction


def _reg(engine, role="candidate", parent=None, name="m"):
    return write_transaction(
        engine,
        lambda s: registry.register_in(
            s,
            f"/models/{name}.safetensors",
            "ab" * 32,
            {"backbone": "tiny"},
            role=role,
            parent_id=parent,
        ),
    )


def test_pi0_is_active_and_candidates_are_not(engine):
    assert registry.active(engine) is None
    a = _reg(engine, role="pi0", name="a")
    b = _reg(engine, parent=a, name="b")
    assert registry.active(engine).id == a
    assert (
        registry.get(engine, b).status == "candidate"
        and registry.get(engine, b).role == "candidate"
    )
    with pytest.raises(registry.RegistryError, match="no model version 99"):
        registry.get(engine, 99)


def test_promotion_and_rollback_walk_back_through_history(engine):
    a = _reg(engine, role="pi0", name="a")
    b = _reg(engine, parent=a, name="b")
    c = _reg(engine, parent=b, name="c")
    registry.promote(engine, b)
    registry.promote(engine, c)
    assert [r.status for r in registry.list_versions(engine)] == ["retired", "retired", "active"]
    assert registry.rollback(engine).id == b
    assert registry.get(engine, c).status == "rejected"
    assert registry.rollback(engine).id == a  # C -> B -> A, not back to C
    with pytest.raises(registry.RegistryError, match="first one activated"):
        registry.rollback(engine)
    assert registry.active(engine).id == a
    # Exactly one active version at every step.
    assert sum(r.status == "active" for r in registry.list_versions(engine)) == 1


def test_rollback_persists_across_restarts(url):
    from storage.schema import open_database

    e = open_database(url)
    a = _reg(e, role="pi0", name="a")
    b = _reg(e, parent=a, name="b")
    registry.promote(e, b)
    e.dispose()
    e2 = open_database(url)  # a new process would see the same log
    assert registry.rollback(e2).id == a
    e2.dispose()
    assert registry.active(open_database(url)).id == a


def test_lineage_and_refusals(engine):
    a = _reg(engine, role="pi0", name="a")
    b = _reg(engine, parent=a, name="b")
    c = _reg(engine, parent=b, name="c")
    assert [r.id for r in registry.lineage(engine, c)] == [c, b, a]
    with pytest.raises(registry.RegistryError, match="is active"):
        registry.set_status(engine, a, "retired")
    registry.set_status(engine, c, "rejected")
    assert registry.get(engine, c).status == "rejected"
    with pytest.raises(registry.RegistryError):
        registry.set_status(engine, c, "active")


def test_a_rejected_version_is_activated_only_with_force(engine):
    a = _reg(engine, role="pi0", name="a")
    b = _reg(engine, parent=a, name="b")
    registry.set_status(engine, b, "rejected")
    with pytest.raises(registry.RejectedModel, match="force"):
        registry.promote(engine, b, reason="activate")
    assert registry.active(engine).id == a  # nothing changed
    assert registry.promote(engine, b, reason="activate", force=True).id == b
    assert registry.active(engine).id == b
