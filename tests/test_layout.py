"""The package's import graph runs one way: no circles, nothing imported from a layer above, no private names
across modules (DESIGN.md, "Imports run one way"). Every import counts: module level, inside functions and
under ``TYPE_CHECKING``. Benchmarks and examples use the public API only.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

_ROOT = Path(__file__).resolve().parents[1]

# Layers, lowest first. A module may import from its own layer or below; within a layer only the cycle check
# applies. Modules are matched by their dotted name or by a package prefix ("limbtorch.carving" covers its
# modules); the longest match wins.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("limbtorch._version", "limbtorch._check"),
    ("limbtorch.lens",),
    ("limbtorch.cameras",),
    ("limbtorch.body",),
    ("limbtorch.silhouette", "limbtorch.carving", "limbtorch.crops", "limbtorch.eigen", "limbtorch.pose",
     "limbtorch.scoring", "limbtorch.proposals"),  # the stages
    ("limbtorch.models",),  # fitted-model types
    ("limbtorch.io",),
    ("limbtorch.capture",),
    ("limbtorch.training", "limbtorch.synthetic", "limbtorch.viz"),
    ("limbtorch.detector",),
    ("limbtorch.metrics", "limbtorch.tracking"),
    ("limbtorch._cli_detect", "limbtorch._cli_info", "limbtorch.synthetic.cli", "limbtorch.cli",
     "limbtorch.__main__", "limbtorch"),
)


def module_names(root: Path, package: str) -> dict[str, Path]:
    """Dotted name -> file of every module of ``package`` under ``root`` (a package is its ``__init__``)."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _package_of(name: str, modules: dict[str, Path]) -> str:
    """The package a module belongs to (a package's own ``__init__`` belongs to itself)."""
    return name if modules[name].name == "__init__.py" else name.rpartition(".")[0]


def imports(name: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, str, int]]:
    """(imported module, imported name or '', line) of every import in one module that names one of
    ``modules`` (relative imports resolved; ``from pkg import sub`` names the submodule ``pkg.sub``)."""
    package = _package_of(name, modules)
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(a.name, "", node.lineno) for a in node.names if a.name in modules]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in modules:
                    found.append((sub, "", node.lineno))
                elif base in modules:
                    found.append((base, alias.name, node.lineno))
    return found


def layer_of(name: str) -> int:
    """Index into ``LAYERS`` of the longest matching entry."""
    best, layer = -1, None
    for i, entries in enumerate(LAYERS):
        for entry in entries:
            if (name == entry or name.startswith(entry + ".")) and len(entry) > best:
                best, layer = len(entry), i
    if layer is None:
        raise KeyError(f"{name}: in no layer of LAYERS; add it")
    return layer


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def layout_problems(root: Path, package: str = "limbtorch", layers: bool = True) -> list[str]:
    """Every import circle, upward import and private name imported across modules, as readable lines."""
    modules = module_names(root, package)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    problems = []
    for name, path in modules.items():
        here = _package_of(name, modules)
        for target, imported, line in imports(name, path, modules):
            where = f"{path.relative_to(root)}:{line}"
            if target != name:
                graph[name].add(target)
            if layers and layer_of(target) > layer_of(name):
                problems.append(f"{where}: {name} imports {target}, a layer above it")
            if _private(imported):
                there = _package_of(target, modules)
                shared = here == there and here != package  # helpers shared inside one subpackage
                if not shared and not (target.startswith(here + ".") and here != package):
                    problems.append(f"{where}: {name} imports the private name {imported} of {target}")
    problems += [f"import circle: {' -> '.join(c)}" for c in _cycles(graph)]
    return list(dict.fromkeys(problems))  # one line per import statement


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle through each strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(_circle(graph, set(comp)))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _circle(graph: dict[str, set[str]], comp: set[str]) -> list[str]:
    """A path from the component's first module back to itself."""
    start = min(comp)
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & comp):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start, *reversed(path[:-1]), start] if len(path) > 1 else [start, v, start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return sorted(comp)


def test_the_package_imports_one_way() -> None:
    assert layout_problems(_ROOT) == []


def test_every_module_has_a_layer() -> None:
    for name in module_names(_ROOT, "limbtorch"):
        layer_of(name)  # KeyError names the module


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def test_a_circle_is_caught_even_through_a_function_local_import(tmp_path: Path) -> None:
    _write(tmp_path, {"pkg/__init__.py": "", "pkg/a.py": "from pkg.b import g\n",
                      "pkg/b.py": "def g():\n    from pkg import a\n", "pkg/c.py": "import pkg.a\n"})
    assert layout_problems(tmp_path, "pkg", layers=False) == ["import circle: pkg.a -> pkg.b -> pkg.a"]


def test_a_circle_added_to_limbtorch_is_caught(tmp_path: Path) -> None:
    # The real package with one deliberate circle: cameras imports the detector back inside a function.
    for path in module_names(_ROOT, "limbtorch").values():
        _write(tmp_path, {str(path.relative_to(_ROOT)): path.read_text()})
    cameras = tmp_path / "limbtorch" / "cameras.py"
    cameras.write_text(cameras.read_text() + "\n\ndef _circle():\n    from limbtorch.detector import Detector\n")
    problems = layout_problems(tmp_path)
    assert any("limbtorch.cameras imports limbtorch.detector, a layer above it" in p for p in problems)
    assert any(p.startswith("import circle:") and "limbtorch.cameras" in p for p in problems)


def test_private_names_across_modules_are_caught(tmp_path: Path) -> None:
    _write(tmp_path, {"pkg/__init__.py": "", "pkg/a.py": "_x = 1\n", "pkg/b.py": "from pkg.a import _x\n",
                      "pkg/sub/__init__.py": "", "pkg/sub/c.py": "_y = 1\n",
                      "pkg/sub/d.py": "from pkg.sub.c import _y\n", "pkg/e.py": "from pkg.sub.c import _y\n"})
    assert layout_problems(tmp_path, "pkg", layers=False) == [
        "pkg/b.py:1: pkg.b imports the private name _x of pkg.a",
        "pkg/e.py:1: pkg.e imports the private name _y of pkg.sub.c"]


@pytest.mark.parametrize("folder", ["benchmarks", "examples"])
def test_benchmarks_and_examples_use_the_public_api(folder: str) -> None:
    bad = []
    for path in sorted((_ROOT / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("limbtorch"):
                names = [a.name for a in node.names]
                if any(_private(p) for p in node.module.split(".")) or any(_private(n) for n in names):
                    bad.append(f"{path.relative_to(_ROOT)}:{node.lineno}: from {node.module} import {names}")
            if isinstance(node, ast.Attribute) and _private(node.attr) and not node.attr.startswith("__"):
                bad.append(f"{path.relative_to(_ROOT)}:{node.lineno}: .{node.attr}")
    assert bad == []
