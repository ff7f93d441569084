"""The house rules of the code, checked over the source (AST only; nothing is imported).

* no import cycles among the modules of ``volatility`` and ``agents`` (function-level imports
  count: they run too, only later);
* no private name (``_x``) taken from another module, by ``from m import _x`` or ``m._x``
  (tests may: they are not modules of the packages);
* ``agents`` never imports ``volatility`` (the trainer knows nothing of the analysis);
* no module over :data:`MAX_LINES` lines.

The allowlists below name today's known offenders in files whose owners are changing them; each
entry is an expected failure (``xfail(strict=True)``), so the entry that gets fixed fails here
as XPASS until it is removed from its list: the lists only shrink.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("agents", "volatility")
MAX_LINES = 600

OVERSIZED = {
    # Modules over MAX_LINES today; split them, then remove them here.
    "agents/tasks/swingup/physics.py": "every numba kernel in one file on purpose: numba's "
                                       "on-disk cache is invalidated per file (see its docstring)",
}

PRIVATE_IMPORTS: dict[tuple[str, str], str] = {
    # (importing module, "module._name") pairs allowed for now, each with the reason; make the
    # name public, then remove the entry. Empty today.
}


@cache
def modules() -> dict[str, Path]:
    """Every module of the packages: dotted name -> file (a package is its ``__init__.py``)."""
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


@cache
def tree(name: str) -> ast.Module:
    return ast.parse(modules()[name].read_text(encoding="utf-8"), str(modules()[name]))


def _module_of(dotted: str) -> str | None:
    """The longest prefix of ``dotted`` that is a module of the packages."""
    parts = dotted.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules():
            return candidate
    return None


def _base(name: str, node: ast.ImportFrom) -> str:
    """The module an ``ImportFrom`` names, relative imports resolved."""
    if not node.level:
        return node.module or ""
    is_package = modules()[name].name == "__init__.py"
    parts = name.split(".")
    parts = parts[: len(parts) - node.level + (1 if is_package else 0)]
    return ".".join(parts + ([node.module] if node.module else []))


def imports(name: str) -> list[tuple[str, str | None, int]]:
    """``(module imported, name taken from it or None, line)`` for every import in ``name``,
    at any depth (in functions and ``if`` blocks too)."""
    found = []
    for node in ast.walk(tree(name)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _module_of(alias.name)
                if target:
                    found.append((target, None, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            base = _base(name, node)
            for alias in node.names:
                if f"{base}.{alias.name}" in modules():  # a module: `from pkg import module`
                    found.append((f"{base}.{alias.name}", None, node.lineno))
                elif base in modules():
                    found.append((base, alias.name, node.lineno))
    return found


def graph() -> dict[str, set[str]]:
    return {name: {target for target, _, _ in imports(name) if target != name}
            for name in modules()}


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:  # the graph is small: recursion is fine
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(edges.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(name: str) -> list[tuple[str, int]]:
    """``("module._name", line)`` for each private name ``name`` takes from another module."""
    found = []
    for target, taken, line in imports(name):
        if taken is not None and _is_private(taken) and target != name:
            found.append((f"{target}.{taken}", line))
    aliases: dict[str, str] = {}  # local name -> module it stands for
    for node in ast.walk(tree(name)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname:
                    if alias.name in modules():
                        aliases[alias.asname] = alias.name
                elif alias.name.split(".")[0] in modules():
                    aliases[alias.name.split(".")[0]] = alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            base = _base(name, node)
            for alias in node.names:
                if f"{base}.{alias.name}" in modules():
                    aliases[alias.asname or alias.name] = f"{base}.{alias.name}"
    for node in ast.walk(tree(name)):
        if not (isinstance(node, ast.Attribute) and _is_private(node.attr)):
            continue
        parts, value = [], node.value
        while isinstance(value, ast.Attribute):
            parts.append(value.attr)
            value = value.value
        if not isinstance(value, ast.Name) or value.id not in aliases:
            continue
        dotted = ".".join([aliases[value.id], *reversed(parts)])
        if dotted in modules() and dotted != name:
            found.append((f"{dotted}.{node.attr}", node.lineno))
    return found


def test_the_checks_see_what_they_look_for():
    """The helpers on a small graph and on names of this repository (so they cannot pass by
    finding nothing)."""
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    assert "volatility.cli.main" in modules() and "agents.core.store" in modules()
    edges = graph()
    assert "volatility.data.records" in edges["volatility.data.runs"]
    assert "volatility.cli.train" in edges["volatility.cli.main"]  # a function-level import
    assert _is_private("_x") and not _is_private("__version__")


def test_no_import_cycles():
    found = cycles(graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_no_private_names_imported_across_modules():
    offenders = [f"{name}:{line} uses {used}" for name in modules()
                 for used, line in private_uses(name) if (name, used) not in PRIVATE_IMPORTS]
    assert not offenders, "private names used across modules: " + "; ".join(offenders)


@pytest.mark.parametrize("pair", sorted(PRIVATE_IMPORTS), ids="{0[0]}-{0[1]}".format)
def test_allowed_private_imports_are_still_needed(pair):
    name, used = pair
    still = name in modules() and used in {u for u, _ in private_uses(name)}
    if still:
        pytest.xfail(f"{name} uses {used}: {PRIVATE_IMPORTS[pair]}")
    pytest.fail(f"{name} no longer uses {used}: remove it from PRIVATE_IMPORTS")


def test_agents_never_imports_volatility():
    offenders = [f"{name}:{line} imports {target}" for name in modules()
                 if name.split(".")[0] == "agents"
                 for target, _, line in imports(name) if target.split(".")[0] == "volatility"]
    assert not offenders, "; ".join(offenders)


def _lines(path: Path) -> int:
    return len(path.read_text(encoding="utf-8").splitlines())


def test_no_module_over_the_line_limit():
    over = {str(p.relative_to(ROOT)): _lines(p) for p in modules().values()
            if _lines(p) > MAX_LINES}
    offenders = [f"{p} ({n} lines)" for p, n in sorted(over.items()) if p not in OVERSIZED]
    assert not offenders, f"modules over {MAX_LINES} lines: {', '.join(offenders)}"


@pytest.mark.parametrize("path", sorted(OVERSIZED))
def test_oversized_modules_are_still_oversized(path):
    file = ROOT / path
    if file.is_file() and _lines(file) > MAX_LINES:
        pytest.xfail(f"{path}: {_lines(file)} lines ({OVERSIZED[path]})")
    pytest.fail(f"{path} is no longer over {MAX_LINES} lines: remove it from OVERSIZED")


def _defined(name: str) -> set[str]:
    """The names a module defines at its top level (functions, classes, assignments)."""
    found = set()
    for node in tree(name).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            found.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            found |= {t.id for t in targets if isinstance(t, ast.Name)}
    return found


def test_the_flat_api_names_the_module_that_defines_each_name():
    """``volatility._EXPORTS`` (``vol.NAME`` -> module) points at the module that defines the
    name, not at one that imports it: the table says where each thing lives."""
    exports = next(node.value for node in tree("volatility").body
                   if isinstance(node, ast.Assign)
                   and any(isinstance(t, ast.Name) and t.id == "_EXPORTS" for t in node.targets))
    table = ast.literal_eval(exports)
    assert "open_run" in table
    wrong = [f"{name}: {module}" for name, module in sorted(table.items())
             if module not in modules() or name not in _defined(module)]
    assert not wrong, "not defined where volatility._EXPORTS says: " + "; ".join(wrong)
