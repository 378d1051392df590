"""The house's shape, checked from the source: imports point one way (every import of every
module, lazy ones, ``TYPE_CHECKING`` ones and ``importlib`` strings included, against the layer
order), no route holds SQL, and no source file is over 600 lines. The checker is itself tested
on a module written to break each rule."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {"sim": 0, "storage": 1, "trainer": 2, "workflow": 3, "webui": 4, "server": 5, "hilobc": 6}
"""A package may import packages of a lower rank, never one of its own rank or higher: sim
imports nothing of ours, storage only sim's vocabulary (``sim.vocab``); the faces (webui, server,
the CLI) sit on the workflow."""
MODULE = re.compile("^(" + "|".join(LAYERS) + r")(\.\w+)*(:[\w.]+)?$")
MAX_LINES = 600
ROUTES = ("server/routes",)
"""Routes call services: they import neither SQLAlchemy, nor the storage engine, nor the ORM
models."""


def imported(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """(line, module) for every import in ``path``: statements at any depth, and module
    names passed to ``importlib.import_module`` / ``__import__`` or written as an entry-point
    string (``pkg.mod:attr``)."""
    out = []
    for n in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(n, ast.Import):
            out += [(n.lineno, a.name) for a in n.names]
        elif isinstance(n, ast.ImportFrom) and n.level == 0 and n.module:
            out.append((n.lineno, n.module))
        elif isinstance(n, ast.ImportFrom):  # relative: resolve against the package
            base = path.relative_to(root).with_suffix("").parts[: -n.level]
            out.append((n.lineno, ".".join([*base, *([n.module] if n.module else [])])))
        elif (isinstance(n, ast.Call) and n.args and isinstance(n.args[0], ast.Constant)
              and isinstance(n.args[0].value, str)
              and ast.unparse(n.func).endswith(("import_module", "__import__"))):  # fmt: skip
            out.append((n.lineno, n.args[0].value))
        elif (isinstance(n, ast.Constant) and isinstance(n.value, str) and ":" in n.value
              and MODULE.match(n.value)):  # fmt: skip
            out.append((n.lineno, n.value.split(":")[0]))
    return out


def upward(root: Path = ROOT) -> list[str]:
    bad = []
    for pkg, rank in LAYERS.items():
        for path in sorted((root / pkg).rglob("*.py")):
            for line, mod in imported(path, root):
                top = mod.split(".")[0]
                if top in LAYERS and top != pkg and LAYERS[top] >= rank:
                    bad.append(f"{path.relative_to(root)}:{line}: {pkg} imports {mod}")
                elif pkg == "storage" and top == "sim" and mod != "sim.vocab":
                    bad.append(f"{path.relative_to(root)}:{line}: storage imports {mod} (only "
                               "sim.vocab: the database needs no simulator)")  # fmt: skip
    return bad


def sql_in_routes(root: Path = ROOT) -> list[str]:
    return [f"{p.relative_to(root)}:{line}: a route imports {mod}"
            for d in ROUTES for p in sorted((root / d).rglob("*.py"))
            for line, mod in imported(p, root)
            if mod.split(".")[0] == "sqlalchemy" or mod in ("storage.engine", "storage.models")]  # fmt: skip


def too_long(root: Path = ROOT) -> list[str]:
    return [f"{p.relative_to(root)}: {n} lines" for pkg in (*LAYERS, "bench")
            for p in sorted((root / pkg).rglob("*.py"))
            if (n := len(p.read_text().splitlines())) > MAX_LINES]  # fmt: skip


def test_imports_point_one_way():
    assert upward() == []


def test_no_route_holds_sql():
    assert sql_in_routes() == []


def test_no_source_file_is_over_600_lines():
    assert too_long() == []


@pytest.mark.parametrize(
    ("where", "code", "rule"),
    [
        ("sim/x.py", "from storage.models import Frame\n", upward),
        ("trainer/x.py", "def f():\n    import workflow.rounds\n", upward),
        (
            "workflow/x.py",
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
            "    from server.loop import Snapshot\n",
            upward,
        ),  # fmt: skip
        ("trainer/x.py", "import importlib\nimportlib.import_module('workflow.rounds')\n", upward),
        ("trainer/x.py", "JOB = 'workflow.rounds:run_queued_round'\n", upward),
        ("webui/x.py", "from server import app\n", upward),
        ("storage/x.py", "import trainer.model\n", upward),
        ("storage/x.py", "from sim.world.core import World\n", upward),
        ("server/routes/x.py", "from sqlalchemy import select\n", sql_in_routes),
        ("server/routes/x.py", "from storage.engine import read_session\n", sql_in_routes),
        ("server/routes/x.py", "from storage.models import Frame\n", sql_in_routes),
        ("hilobc/x.py", "x = 1\n" * 601, too_long),
    ],
)
def test_the_checker_catches_each_breach(tmp_path, where, code, rule):
    for pkg in LAYERS:
        (tmp_path / pkg).mkdir()
    (tmp_path / "bench").mkdir()
    (tmp_path / where).parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / where).write_text(code)
    assert len(rule(tmp_path)) == 1, rule(tmp_path)
    (tmp_path / where).write_text("import sim.world\nfrom trainer import model\n"
                                  if where.startswith(("workflow", "webui")) else "x = 1\n")  # fmt: skip
    assert rule(tmp_path) == []
