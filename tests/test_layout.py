"""The package's dependency graph runs one way along the data path (DESIGN.md)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "contactjax"
# Shared by every stage; they import only each other.
SHARED = ("_args", "_types", "_files", "_mjx_import", "config", "nn", "ode", "parallel")
# The data path, in order: a stage imports only from itself, earlier stages and SHARED.
STAGES = ("sim", "render", "data", "perception", "model", "train", "eval", "control")
# Above the data path: the public API, the main job, the command line.
TOP = ("__init__", "main_job", "cli", "__main__")


def _unit(module: str) -> str:
    """contactjax.a.b -> "a" (the stage folder or top-level module)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _rank(unit: str) -> int:
    if unit in SHARED:
        return -1
    if unit in STAGES:
        return STAGES.index(unit)
    if unit in TOP:
        return len(STAGES) + TOP.index(unit)
    raise AssertionError(f"contactjax/{unit}: not placed in the layout (tests/test_layout.py)")


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported contactjax module) of every import in a file, nested ones included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "contactjax":  # from contactjax import parallel, ode
                out += [(node.lineno, f"contactjax.{a.name}") for a in node.names]
            elif node.module.startswith("contactjax."):
                out.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("contactjax")]
    return out


def _modules():
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG.parent).with_suffix("")
        yield path, ".".join(rel.parts)


@pytest.mark.parametrize("path, module", list(_modules()), ids=lambda v: str(v))
def test_no_module_imports_a_later_stage(path, module):
    me = _unit(module)
    mine = _rank(me)
    for line, imported in _imports(path):
        other = _unit(imported)
        assert other != "cli" or me == "__main__", f"{module}:{line} imports the CLI"
        if me in SHARED:
            assert other in SHARED, f"{module}:{line}: shared module imports stage {other}"
        else:
            assert _rank(other) <= mine, (f"{module}:{line} imports contactjax.{other}, a later "
                                          f"stage than {me}")


def test_the_layout_names_every_folder():
    units = {p.name if p.is_dir() else p.stem for p in PKG.iterdir()
             if (p.is_dir() and (p / "__init__.py").exists()) or p.suffix == ".py"}
    assert units <= set(SHARED) | set(STAGES) | set(TOP), units - set(SHARED + STAGES + TOP)
