"""The modules of sem_sfm/ form layers: no module imports (directly or through others) a module that imports it.

Every ``import`` / ``from ... import`` of a module counts, at module level or inside a function: a function-level
import only delays a cycle, it does not remove it. ``from . import x`` counts as an import of the submodule ``x``
when ``x`` is one. The implicit import of a parent package (``sem_sfm.model`` when ``sem_sfm.model.sem`` is
imported) is not counted: a package's ``__init__`` importing its own submodules is no cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "sem_sfm"


def module_files(package: Path = PACKAGE) -> dict[str, tuple[Path, bool]]:
    """``{dotted module name: (file, is_package)}`` of every ``.py`` file under ``package``."""
    mods = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        mods[".".join(parts)] = (path, is_pkg)
    return mods


def imported_modules(name: str, path: Path, is_pkg: bool, known: set[str]) -> set[str]:
    """The modules of ``known`` that module ``name`` (in ``path``) imports anywhere in its source."""
    root = name.split(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == root:
                    found.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                if node.level > 1:
                    base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
                if target.split(".")[0] != root:
                    continue
            found.add(target)
            for alias in node.names:  # `from . import x` / `from .model import sem`: submodules
                if f"{target}.{alias.name}" in known:
                    found.add(f"{target}.{alias.name}")
    return {m for m in found if m in known and m != name}


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    mods = module_files(package)
    known = set(mods)
    return {name: imported_modules(name, path, is_pkg, known) for name, (path, is_pkg) in mods.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle ``[a, b, ..., a]`` of ``graph`` (depth-first search, names in sorted order), or ``None``."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph.get(v, ())):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state:
                cycle = visit(w)
                if cycle:
                    return cycle
        path.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state:
            cycle = visit(v)
            if cycle:
                return cycle
    return None


def all_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """A cycle of each strongly connected component with more than one module (so every tangle is named)."""
    cycles = []
    remaining = dict(graph)
    while True:
        cycle = find_cycle(remaining)
        if cycle is None:
            return cycles
        cycles.append(cycle)
        # drop the edge that closes the cycle and look for the next one
        remaining = {k: set(v) for k, v in remaining.items()}
        remaining[cycle[-2]].discard(cycle[-1])


def test_graph_reader_sees_every_kind_of_import(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .leaf import x\n")
    (pkg / "sub" / "leaf.py").write_text("x = 1\n")
    (pkg / "a.py").write_text("import os\nfrom . import b\n")
    (pkg / "b.py").write_text("def f():\n    from .sub import leaf\n    import pkg.c\n")
    (pkg / "c.py").write_text("from .sub.leaf import x\nfrom ..outside import y\n")
    (pkg / "sub" / "up.py").write_text("from .. import a\nfrom ..c import z\n")
    g = import_graph(pkg)
    assert g["pkg.a"] == {"pkg", "pkg.b"}  # `from . import b`: the package and its submodule b
    assert g["pkg.b"] == {"pkg.sub", "pkg.sub.leaf", "pkg.c"}  # function-level, relative and absolute
    assert g["pkg.c"] == {"pkg.sub.leaf"}
    assert g["pkg.sub"] == {"pkg.sub.leaf"}
    assert g["pkg.sub.up"] == {"pkg", "pkg.a", "pkg.c"}
    assert find_cycle(g) is None
    (pkg / "sub" / "leaf.py").write_text("def g():\n    from .up import a\n")  # leaf -> up -> a -> b -> leaf
    cycle = find_cycle(import_graph(pkg))
    assert cycle is not None and cycle[0] == cycle[-1]
    assert {"pkg.a", "pkg.b", "pkg.sub.leaf", "pkg.sub.up"} <= set(cycle)


def test_no_import_cycle():
    graph = import_graph()
    assert {"sem_sfm.match", "sem_sfm.workflow", "sem_sfm.mapping", "sem_sfm.images"} <= set(graph)
    assert "sem_sfm.images" in graph["sem_sfm.match"]  # the reader sees real imports
    cycles = all_cycles(graph)
    assert not cycles, "import cycle(s) in sem_sfm/:\n" + "\n".join("  " + " -> ".join(c) for c in cycles)
