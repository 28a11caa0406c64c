"""The package's layering, read from the source with `ast` (nothing is imported): no import circle, core/ free of
Blender, core/settings.py free of torch. docs/architecture.md explains the layers."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]  # the repository root is the package dora_face
PKG = "dora_face"
BLENDER_TOP = {"bpy", "mathutils", "bmesh", "gpu", "bpy_extras"}
BLENDER_SIDE = ("dora_addon", "operators", "panels")


def _modules(root: Path = ROOT) -> dict[str, Path]:
    """Dotted module name -> file, for every .py of the package (tests/ and scripts/ are not part of it)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if rel.parts[0] in ("tests", "scripts", "build", "dist") or any(p.startswith(".") for p in rel.parts):
            continue
        parts = [PKG, *rel.with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> tuple[set[str], set[str]]:
    """(modules of the package that `name` imports, top-level names of outside packages it imports), counting
    imports inside functions too. A submodule import also imports its parent packages (Python runs their
    __init__), except the importer's own ancestors."""
    is_pkg = path.name == "__init__.py"
    here = name if is_pkg else name.rpartition(".")[0]
    inside, outside = set(), set()

    def resolve(target: str) -> None:
        parts = target.split(".")
        while parts and ".".join(parts) not in modules:  # `from x import Name`: the module is x
            parts.pop()
        for k in range(2, len(parts) + 1):
            mod = ".".join(parts[:k])
            if mod != name and not name.startswith(mod + "."):
                inside.add(mod)

    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                top = a.name.split(".")[0]
                resolve(a.name) if top == PKG else outside.add(top)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            elif (node.module or "").split(".")[0] == PKG:
                mod = node.module
            else:
                outside.add((node.module or "").split(".")[0])
                continue
            for a in node.names:
                resolve(f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod)
    return inside, outside


def _graph(root: Path = ROOT):
    modules = _modules(root)
    graph, outside = {}, {}
    for name, path in modules.items():
        graph[name], outside[name] = _imports(name, path, modules)
    return graph, outside


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (or a self-import), as sorted lists."""
    index, low, stack, on, comps = {}, {}, [], set(), []

    def visit(v):  # Tarjan; the graph is small, recursion is fine
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
            if len(comp) > 1 or v in graph.get(v, ()):
                comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return comps


def test_the_graph_sees_relative_function_level_and_parent_imports():
    graph, outside = _graph()
    # a sanity check of the parser itself, so that an empty graph cannot pass the tests below
    assert len(graph) > 30 and sum(map(len, graph.values())) > 60
    assert f"{PKG}.core.reconstruct.pipeline" in graph[f"{PKG}.core.api"]  # inside reconstruct(): lazy import
    assert f"{PKG}.core.reconstruct" in graph[f"{PKG}.core.api"]  # the package __init__ runs first
    assert f"{PKG}.core.settings" in graph[f"{PKG}.core.posterior"]  # `from .settings import ...`
    assert "torch" in outside[f"{PKG}.core.render.model"]
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle():
    cycles = find_cycles(_graph()[0])
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_core_never_imports_blender():
    graph, outside = _graph()
    bad = []
    for name in graph:
        if name.startswith(f"{PKG}.core"):
            bad += [f"{name} imports {m}" for m in sorted(outside[name] & BLENDER_TOP)]
            bad += [f"{name} imports {m}" for m in sorted(graph[name])
                    if m.split(".")[1:2] and m.split(".")[1] in BLENDER_SIDE]
    assert not bad, bad


def test_core_never_imports_the_benchmarks_or_training():
    """benchmarks/ and training/ stay out of the extension zip; `dora bench` reaches benchmarks/ through an entry
    point (core/cli.py PLUGIN_GROUP), never an import, and nothing of the source mentions the old path."""
    graph, _ = _graph()
    bad = [f"{name} imports {m}" for name in graph if name.startswith(f"{PKG}.core")
           for m in sorted(graph[name]) if m.split(".")[1:2] and m.split(".")[1] in ("benchmarks", "training")]
    assert not bad, bad
    assert f"{PKG}.benchmarks.bench" in graph and f"{PKG}.core.bench" not in graph
    assert f"{PKG}.core.settings" in graph[f"{PKG}.benchmarks.bench"]  # the arrow points into core
    sources = [p for p in (ROOT / "core").rglob("*.py")]
    assert not [p for p in sources if "benchmarks.fidelity" in p.read_text(encoding="utf-8")]


def test_settings_imports_no_torch_even_indirectly():
    graph, outside = _graph()
    start = f"{PKG}.core.settings"
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += graph[m]
    heavy = {m: sorted(outside[m] & {"torch", "numpy"}) for m in seen if outside[m] & {"torch", "numpy"}}
    assert not heavy, f"core/settings.py reaches torch/numpy through {heavy}"
    # and in a real interpreter: the Blender UI imports this module on its main thread
    code = (f"import sys; import {start}; bad = [m for m in ('torch', 'numpy') if m in sys.modules]; "
            "print(*bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, f"importing core.settings loaded {r.stdout.strip() or r.stderr}"
