"""The package's import graph runs one way: no circles, nothing imported from a layer above, no private names
across modules (../shared/DESIGN.md, "Imports run one way"). Every import counts: module level, inside functions
and under ``TYPE_CHECKING``. A private module (``_name.py``) is its package's: only modules inside that package
import it. Benchmarks and examples use the public API only.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

_ROOT = Path(__file__).resolve().parents[1]

# Layers, lowest first. A module may import from its own layer or below; within a layer only the cycle check
# applies. Modules are matched by their dotted name or by a package prefix ("limbtorch.carving" covers its
# modules), the longest match winning; the root package's entry matches the root ``__init__`` alone.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("limbtorch._version", "limbtorch._check", "limbtorch._random"),
    ("limbtorch.lens",),
    ("limbtorch.cameras",),
    ("limbtorch.body",),
    ("limbtorch._sampling",),  # the crops' sampling, unchecked (crops and _scoring call it)
    ("limbtorch.silhouette", "limbtorch.carving", "limbtorch.person", "limbtorch.crops", "limbtorch.eigen",
     "limbtorch.pose", "limbtorch._scoring", "limbtorch.scoring", "limbtorch.proposals"),  # the stages (_scoring:
    # scoring unchecked, for scoring and the detector)
    ("limbtorch.models",),  # fitted-model types
    ("limbtorch.io",),
    ("limbtorch.capture",),
    ("limbtorch.training", "limbtorch.synthetic", "limbtorch.viz"),
    ("limbtorch.detector",),
    ("limbtorch.metrics", "limbtorch.tracking"),
    ("limbtorch.runner",),  # batch runs, the Ray backend
    ("limbtorch._cli_detect", "limbtorch._cli_export", "limbtorch._cli_info", "limbtorch._cli_overlay",
     "limbtorch.synthetic.cli", "limbtorch.cli", "limbtorch.__main__", "limbtorch"),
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


def layer_of(name: str, root: str = "limbtorch") -> int:
    """Index into ``LAYERS`` of the longest matching entry."""
    best, layer = -1, None
    for i, entries in enumerate(LAYERS):
        for entry in entries:
            prefix = entry != root and name.startswith(entry + ".")
            if (name == entry or prefix) and len(entry) > best:
                best, layer = len(entry), i
    if layer is None:
        raise KeyError(f"{name}: in no layer of LAYERS; add it")
    return layer


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _private_module_owner(target: str) -> str | None:
    """The package that owns the innermost private module on ``target``'s path (None: no private module)."""
    parts = target.split(".")
    owner = None
    for i in range(1, len(parts)):
        if _private(parts[i]):
            owner = ".".join(parts[:i])
    return owner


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
            owner = _private_module_owner(target)
            if owner is not None and not (name == owner or name.startswith(owner + ".")):
                problems.append(f"{where}: {name} imports {target}, private to {owner}")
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


def test_private_modules_stay_in_their_package(tmp_path: Path) -> None:
    # Found in review: a private module imported from outside its package had passed.
    _write(tmp_path, {"pkg/__init__.py": "", "pkg/_base.py": "X = 1\n", "pkg/a.py": "from pkg._base import X\n",
                      "pkg/sub/__init__.py": "", "pkg/sub/_impl.py": "Y = 1\n",
                      "pkg/sub/b.py": "from pkg.sub._impl import Y\nfrom pkg._base import X\n",
                      "pkg/c.py": "from pkg.sub._impl import Y\n", "pkg/d.py": "import pkg.sub._impl\n",
                      "pkg/e.py": "from pkg.sub import _impl\n"})
    assert layout_problems(tmp_path, "pkg", layers=False) == [
        "pkg/c.py:1: pkg.c imports pkg.sub._impl, private to pkg.sub",
        "pkg/d.py:1: pkg.d imports pkg.sub._impl, private to pkg.sub",
        "pkg/e.py:1: pkg.e imports pkg.sub._impl, private to pkg.sub"]


def test_an_unlisted_module_is_no_top_layer_module() -> None:
    # Found in review: the root package's entry had matched every module, so a new module sat on top unseen.
    with pytest.raises(KeyError, match="limbtorch.brandnew"):
        layer_of("limbtorch.brandnew")
    assert layer_of("limbtorch") == len(LAYERS) - 1


@pytest.mark.parametrize("folder", ["benchmarks", "examples"])
def test_benchmarks_and_examples_use_the_public_api(folder: str) -> None:
    bad = []
    for path in sorted((_ROOT / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                bad += [f"{path.relative_to(_ROOT)}:{node.lineno}: import {a.name}" for a in node.names
                        if a.name.startswith("limbtorch") and any(_private(p) for p in a.name.split("."))]
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("limbtorch"):
                names = [a.name for a in node.names]
                if any(_private(p) for p in node.module.split(".")) or any(_private(n) for n in names):
                    bad.append(f"{path.relative_to(_ROOT)}:{node.lineno}: from {node.module} import {names}")
            if isinstance(node, ast.Attribute) and _private(node.attr) and not node.attr.startswith("__"):
                bad.append(f"{path.relative_to(_ROOT)}:{node.lineno}: .{node.attr}")
    assert bad == []
