"""The package's dependency graph runs one way along the data path (README.md, "Layout"): no
module imports a later stage, no module takes another package's private names, and no
modules import each other in a cycle (lazy imports inside functions count).

And no function in contactjax/ is longer than 60 lines (from its `def` to its last line,
docstring included) or takes more than 10 parameters (self, *args and **kwargs count), unless
the line directly above its `def`, or above its first decorator, is a comment

    # long: <the reason it is not split>

with a reason after the colon."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "contactjax"
# Shared by every stage; they import only each other.
SHARED = ("_args", "_figures", "_files", "_mjx_import", "_types", "config", "nn", "ode",
          "parallel")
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


def _imports(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, imported contactjax module) of every import in a file, nested ones included."""
    out = []
    for node in ast.walk(tree):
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


def _name(module: str) -> str:
    """The import name of a module file's dotted path (a package's __init__ is the package)."""
    return module.removesuffix(".__init__")


MODULES = {_name(m) for _, m in _modules()}


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _module_names(tree: ast.AST, known: set[str]) -> dict[str, str]:
    """{local name: contactjax module} of every name bound to a module by an import."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for a in node.names:
                if f"{node.module}.{a.name}" in known:
                    out[a.asname or a.name] = f"{node.module}.{a.name}"
        elif isinstance(node, ast.Import):
            out.update({a.asname: a.name for a in node.names if a.asname and a.name in known})
    return out


def private_uses(tree: ast.AST, me: str, known: set[str]) -> list[tuple[int, str]]:
    """(line, what) of every private name of another unit that module `me` uses: a private
    module inside another stage (`contactjax.ode._loop`), `from ... import _name`, or
    `module._name` of an imported module."""
    out = []
    unit = _unit(me)
    for line, imported in _imports(tree):
        inner = imported.split(".")[2:]  # a top-level _module (_types) is the package's own
        if _unit(imported) != unit and any(_private(p) for p in inner):
            out.append((line, imported))
    for node in ast.walk(tree):
        if (isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                and node.module.startswith("contactjax") and _unit(node.module) != unit):
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names
                    if _private(a.name)]
    aliases = _module_names(tree, known)
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in aliases and _private(node.attr)
                and _unit(aliases[node.value.id]) != unit):
            out.append((node.lineno, f"{aliases[node.value.id]}.{node.attr}"))
    return out


def import_graph(trees: dict[str, ast.AST], known: set[str]) -> dict[str, set[str]]:
    """{module: the contactjax modules it imports} (`from pkg import sub` is the submodule)."""
    graph = {}
    for me, tree in trees.items():
        edges = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in known:
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    edges.add(sub if sub in known else node.module)
            elif isinstance(node, ast.Import):
                edges.update(a.name for a in node.names if a.name in known)
        graph[me] = edges - {me}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every import cycle found by a depth-first search, each as [a, b, ..., a]."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    found, path = [], []

    def visit(u: str) -> None:
        state[u] = 1
        path.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                found.append(path[path.index(v):] + [v])
            elif v not in state:
                visit(v)
        path.pop()
        state[u] = 2

    for u in sorted(graph):
        if u not in state:
            visit(u)
    return found


TREES = {_name(m): ast.parse(p.read_text()) for p, m in _modules()}


@pytest.mark.parametrize("path, module", list(_modules()), ids=lambda v: str(v))
def test_no_module_imports_a_later_stage(path, module):
    me = _unit(module)
    mine = _rank(me)
    for line, imported in _imports(TREES[_name(module)]):
        other = _unit(imported)
        assert other != "cli" or me == "__main__", f"{module}:{line} imports the CLI"
        if me in SHARED:
            assert other in SHARED, f"{module}:{line}: shared module imports stage {other}"
        else:
            assert _rank(other) <= mine, (f"{module}:{line} imports contactjax.{other}, a later "
                                          f"stage than {me}")


def test_config_imports_no_stage_nor_shared_package():
    """contactjax/config/ describes every stage, so it imports none of them (nor nn/, ode/):
    its modules import only each other."""
    mine = {m: t for m, t in TREES.items() if _unit(m) == "config"}
    assert len(mine) > 5, sorted(mine)
    bad = [(m, line, imported) for m, t in mine.items() for line, imported in _imports(t)
           if _unit(imported) != "config"]
    assert not bad, f"config modules import other packages: {bad}"


@pytest.mark.parametrize("module", sorted(TREES))
def test_no_module_uses_another_packages_private_names(module):
    bad = private_uses(TREES[module], module, MODULES)
    assert not bad, (f"{module} uses private names of other packages (give the fact a public "
                     f"name where it is made): {bad}")


def test_no_import_cycles():
    found = cycles(import_graph(TREES, MODULES))
    assert not found, "import cycles: " + "; ".join(" -> ".join(c) for c in found)


def test_the_layout_names_every_folder():
    units = {p.name if p.is_dir() else p.stem for p in PKG.iterdir()
             if (p.is_dir() and (p / "__init__.py").exists()) or p.suffix == ".py"}
    assert units <= set(SHARED) | set(STAGES) | set(TOP), units - set(SHARED + STAGES + TOP)


def _layout_section() -> str:
    text = (PKG.parent / "README.md").read_text()
    start = text.index("## Layout")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def test_the_readme_layout_names_files_that_exist_and_every_unit():
    """README's Layout section is where a newcomer finds the file of each stage: keep it true."""
    section = _layout_section()
    named = re.findall(r"`([\w/]+\.py)`", section)
    assert len(named) > 20, named
    basenames = {p.name for p in PKG.rglob("*.py")}
    # a path is inside contactjax/ or the repository; a bare name is a module of some stage
    missing = [n for n in named if not ((PKG / n).is_file() or (PKG.parent / n).is_file()
                                        if "/" in n else n in basenames)]
    assert not missing, f"README.md's Layout section names files that do not exist: {missing}"
    for unit in (*STAGES, *SHARED):
        assert re.search(rf"`{unit}(/|\.py)", section), f"README's Layout never names {unit}"


# ---------------------------------------------------------------------------- function sizes

MAX_LINES = 60  # a function's lines, def to last line, docstring included (decorators not)
MAX_PARAMS = 10  # every parameter: positional, keyword-only, *args, **kwargs, self
LONG = re.compile(r"#\s*long:\s*\S")  # "# long: <why>", the reason not empty


def _n_params(a: ast.arguments) -> int:
    return (len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + (a.vararg is not None)
            + (a.kwarg is not None))


def oversized(source: str) -> list[tuple[int, str, int, int]]:
    """(line, name, lines, parameters) of every function of `source` longer than MAX_LINES or
    with more than MAX_PARAMS parameters whose def (or first decorator) is not directly below
    a `# long: <why>` comment. Nested functions count on their own."""
    lines = source.splitlines()
    out = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        n, k = node.end_lineno - node.lineno + 1, _n_params(node.args)
        first = min([node.lineno] + [d.lineno for d in node.decorator_list])
        if (n > MAX_LINES or k > MAX_PARAMS) and not (first >= 2 and LONG.search(lines[first - 2])):
            out.append((node.lineno, node.name, n, k))
    return out


def test_no_function_is_longer_than_60_lines_or_takes_more_than_10_parameters():
    """Issue 33's goal: split a longer function by concern, and group many parameters into a
    small frozen options object. Where splitting would hurt (one template literal), the line
    directly above the def (or its first decorator) says why, as `# long: <reason>`."""
    bad = [f"{path.relative_to(PKG.parent)}:{line} {name}: {n} lines, {k} parameters"
           for path, _ in _modules() for line, name, n, k in oversized(path.read_text())]
    assert not bad, ("functions over 60 lines or 10 parameters, with no `# long: <why>` "
                     "comment directly above the def:\n" + "\n".join(bad))


# ---------------------------------------------------------------------------- the checks fail


def test_the_private_name_check_catches_each_form():
    known = {"contactjax.sim", "contactjax.sim.rollout", "contactjax.ode", "contactjax.ode._loop",
             "contactjax._types"}
    src = ("from contactjax.sim import rollout as ro\n"
           "from contactjax.sim.rollout import _static, simulate\n"
           "from contactjax.ode._loop import integrate\n"
           "from contactjax._types import Array\n"
           "def f(st: ro._Static, p):\n"
           "    return ro.TrajParams(*p)._replace(plan=None), ro.__name__\n")
    found = private_uses(ast.parse(src), "contactjax.control.env", known)
    assert sorted(found) == [(2, "contactjax.sim.rollout._static"),
                             (3, "contactjax.ode._loop"), (5, "contactjax.sim.rollout._Static")]
    # inside its own package a private name is the package's business
    assert private_uses(ast.parse(src), "contactjax.sim.scene", known) == [
        (3, "contactjax.ode._loop")]


def test_the_cycle_check_catches_a_lazy_import():
    known = {"contactjax.control", "contactjax.control.env", "contactjax.control.tasks"}
    trees = {"contactjax.control.env": ast.parse(
                 "def reset():\n    from contactjax.control import tasks\n"),
             "contactjax.control.tasks": ast.parse("from contactjax.control.env import Env\n"),
             "contactjax.control": ast.parse("")}
    assert cycles(import_graph(trees, known)) == [
        ["contactjax.control.env", "contactjax.control.tasks", "contactjax.control.env"]]
    del trees["contactjax.control.env"]
    assert cycles(import_graph(trees, known)) == []


def test_the_size_check_catches_long_and_wide_functions_and_honours_the_reason():
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_LINES - 1))  # def + 59 lines: 60
    src = ("def fits(a, b, c, d, e, f, g, h, i, j):\n" + body
           + "def long_one():\n" + body + "    return 0\n"
           + "def wide(a, b, c, d, e, f, g, h, i, *j, k):\n    pass\n"
           + "# long: one XML template literal\ndef allowed():\n" + body + "    return 0\n"
           + "# long: a reason above the decorator\n@staticmethod\ndef decorated(a, b, c, d, e,"
           " f, g, h, i, j, **k):\n    pass\n"
           + "# long:\ndef no_reason():\n" + body + "    return 0\n"
           + "class C:\n    def method(self, a, b, c, d, e, f, g, h, i, j):\n        pass\n")
    found = [(name, n, k) for _, name, n, k in oversized(src)]
    assert found == [("long_one", MAX_LINES + 1, 0), ("wide", 2, MAX_PARAMS + 1),
                     ("no_reason", MAX_LINES + 1, 0), ("method", 2, MAX_PARAMS + 1)], found

