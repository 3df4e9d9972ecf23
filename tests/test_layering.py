"""The package layering of docs/architecture.md, checked on every import (lazy ones included).

Every module of ``common``, ``fusion``, ``estimators``, ``dgml`` and ``eval`` is parsed with
``ast`` and every ``import`` / ``from ... import`` anywhere in it (module level, inside
functions, under ``if``) is an edge. An edge from one package to another must be in
:data:`ALLOWED`; torch may be imported only in ``dgml/`` and ``estimators/dgml.py``; ``common``
imports only the standard library, numpy and OpenCV; no two modules import each other
through a cycle. ``python tests/test_layering.py`` prints the edge counts.
"""

from __future__ import annotations

import ast
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "fusion", "estimators", "dgml", "eval")
#: package -> the other packages of ours it may import (the table in docs/architecture.md)
ALLOWED = {
    "common": set(),
    "fusion": {"common"},
    "estimators": {"fusion", "dgml", "common"},
    "dgml": {"fusion", "common"},
    "eval": {"common", "fusion", "estimators", "dgml"},
}
TORCH_MODULES = ("dgml", "estimators.dgml")  # a package prefix or a module name
COMMON_THIRD_PARTY = {"numpy", "cv2"}


def modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the five packages."""
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def imports(module: str, path: Path) -> list[str]:
    """Every module name ``path`` imports (``from a import b`` counts ``a`` and ``a.b``)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node, module, path.name == "__init__.py")
            out.append(base)
            out += [f"{base}.{a.name}" for a in node.names]
    return out


def edges() -> set[tuple[str, str]]:
    """(importer, imported) pairs where both are modules of ours."""
    mods = modules()
    return {(m, n) for m, f in mods.items() for n in imports(m, f) if n in mods and n != m}


def _violations() -> list[str]:
    out = []
    for m, n in sorted(edges()):
        src, dst = m.split(".")[0], n.split(".")[0]
        if src != dst and dst not in ALLOWED[src]:
            out.append(f"{m} imports {n}: {src} may import only {sorted(ALLOWED[src]) or 'none'}")
    return out


def _torch_outside() -> list[str]:
    def allowed(m: str) -> bool:
        return any(m == t or m.startswith(t + ".") for t in TORCH_MODULES)

    return [f"{m} imports {n}" for m, f in modules().items() if not allowed(m)
            for n in imports(m, f) if n.split(".")[0] == "torch"]


def _common_third_party() -> list[str]:
    ok = set(sys.stdlib_module_names) | COMMON_THIRD_PARTY | {"common", "__future__"}
    return [f"{m} imports {n}" for m, f in modules().items() if m.split(".")[0] == "common"
            for n in imports(m, f) if n and n.split(".")[0] not in ok]


def cycles() -> list[list[str]]:
    """Strongly connected module groups (size > 1) of the import graph (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for m, n in edges():
        if not n.startswith(m + "."):  # a package importing its own submodule is not a cycle
            graph.setdefault(m, set()).add(n)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_edge_against_the_layering_table():
    assert _violations() == []


def test_torch_only_in_dgml_and_the_dgml_estimator():
    assert _torch_outside() == []


def test_common_imports_only_stdlib_numpy_and_opencv():
    assert _common_third_party() == []


def test_no_import_cycles_between_modules():
    assert cycles() == []


def test_the_walk_sees_lazy_imports(tmp_path):
    """The checker is not vacuous: a function-level import and a relative import count."""
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from eval.store import Dataset\n\nfrom .data import x\n")
    got = imports("dgml.probe", probe)
    assert {"eval.store", "eval.store.Dataset", "dgml.data", "dgml.data.x"} <= set(got)
    assert len(edges()) > 100 and len(modules()) > 50


if __name__ == "__main__":
    e = edges()
    pkg = Counter((m.split(".")[0], n.split(".")[0]) for m, n in e)
    print(f"{len(modules())} modules, {len(e)} module import edges, "
          f"{sum(1 for a, b in pkg if a != b)} package pairs; violations "
          f"{len(_violations())}, torch outside {len(_torch_outside())}, cycles {len(cycles())}")
    for line in _violations() + _torch_outside() + _common_third_party():
        print("  ", line)
    for c in cycles():
        print("   cycle:", " <-> ".join(c))
