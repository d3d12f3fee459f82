"""The package layout: the application layer lives in ``reliefops.app``; the old module
paths ``reliefops.cli`` / ``reliefops.scene`` / ``reliefops.demo`` are deprecated aliases that
warn on import, and nothing in the package (``import reliefops`` included) imports them.  The
imports read as the pipeline: none is circular, none runs back up a layer, and modules import
at their top, not inside functions (only optional dependencies may be imported late)."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "reliefops"
ALIASES = ("cli", "scene", "demo")


@pytest.mark.parametrize("name", ALIASES)
def test_old_paths_are_deprecated_aliases_of_the_app_modules(name, monkeypatch):
    new = importlib.import_module(f"reliefops.app.{name}")
    monkeypatch.delitem(sys.modules, f"reliefops.{name}", raising=False)  # import it afresh
    with pytest.warns(DeprecationWarning, match=rf"reliefops\.{name} is deprecated .* moved "
                      rf"to reliefops\.app\.{name} \(import from there\)"):
        old = importlib.import_module(f"reliefops.{name}")
    assert old.__all__ == new.__all__
    public = [k for k in vars(new) if not k.startswith("_")]
    assert set(new.__all__) <= set(public)
    for attr in public:  # __all__ re-exported, the other public names forwarded
        assert getattr(old, attr) is getattr(new, attr), attr
    with pytest.raises(AttributeError):
        old._not_forwarded  # noqa: B018


def _modules() -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def test_nothing_in_the_package_imports_the_aliases_or_the_app():
    """Importing every module of the library loads no ``reliefops.app`` module (the app sits
    on top), and importing every module, the app's included, loads no deprecated alias."""
    aliases = [f"reliefops.{n}" for n in ALIASES]
    library = [m for m in _modules() if m not in aliases and not m.startswith("reliefops.app")
               and m != "reliefops.__main__"]
    app = [m for m in _modules() if m.startswith("reliefops.app")]
    code = f"""
import importlib, sys
for m in {library!r}:
    importlib.import_module(m)
print(sorted(m for m in sys.modules if m.startswith("reliefops.app")))
for m in {app!r}:
    importlib.import_module(m)
print(sorted(m for m in sys.modules if m in {aliases!r}))
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("\n")[:2] == ["[]", "[]"], proc.stdout


# -- the import graph, read from the source (every import, at any depth) ---------------------

# Layers, bottom up (docs/architecture.md); a module may import from its own layer and the
# ones below.  A prefix names a package and everything in it; the longest matching prefix
# decides.
LAYERS = {
    "reliefops._validation": 0, "reliefops._cache": 0, "reliefops._cubemap": 0,
    "reliefops._cubemip": 0, "reliefops.budget": 0,
    "reliefops.engines": 0,
    "reliefops.types": 1,
    "reliefops.ops": 2,
    "reliefops.fragments": 3, "reliefops.render": 3, "reliefops.warp_frame": 3,
    "reliefops.objects": 4,
    "reliefops.io": 5, "reliefops.modules": 5, "reliefops.data": 5,
    "reliefops.app": 6, "reliefops": 6, "reliefops.__main__": 6,
    **{f"reliefops.{name}": 6 for name in ALIASES},
}
# Imports inside a function on purpose: (file, module, why).
LATE_BY_DESIGN = {
    ("reliefops/types.py", "kornia.geometry.camera"):
        "kornia adds ~0.3 s to `import reliefops`; only Camera.to_kornia needs it",
}


def _layer(module: str) -> int:
    prefixes = [p for p in LAYERS if module == p or module.startswith(p + ".")]
    return LAYERS[max(prefixes, key=len)]


def _imports(tree: ast.AST, modules: set[str]) -> set[str]:
    """The reliefops modules ``tree`` imports (``from pkg import mod`` names the module)."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "reliefops"}
        elif (isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
              and node.module.split(".")[0] == "reliefops"):
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found.add(sub if sub in modules else node.module)
    return found


def _graph() -> dict[str, set[str]]:
    paths = {m: ROOT / (m.replace(".", "/") + ".py") for m in _modules()}
    paths = {m: p if p.is_file() else p.with_suffix("") / "__init__.py" for m, p in paths.items()}
    return {m: _imports(ast.parse(p.read_text(encoding="utf-8")), set(paths)) - {m}
            for m, p in paths.items()}


def test_imports_have_no_cycles_and_do_not_run_back_up():
    graph = _graph()
    assert "reliefops.ops.fetch" in graph["reliefops.ops.raymarch"]  # the reader sees imports
    upward = sorted((m, t) for m, targets in graph.items() for t in targets
                    if _layer(t) > _layer(m))
    assert not upward, f"imports that run back up a layer: {upward}"
    cycles, state = [], {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for target in sorted(graph[module]):
            if state.get(target) == "open":
                cycles.append(path[path.index(target):] + [module, target])
            elif target not in state:
                visit(target, path + [module])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [])
    assert not cycles, f"circular imports: {cycles}"


def _optional(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    """Whether an import sits in a ``try`` whose handlers catch ImportError (an optional
    dependency)."""
    while node in parents:
        node, child = parents[node], node
        if isinstance(node, ast.Try) and child in node.body:
            names = {ast.unparse(h.type) for h in node.handlers if h.type is not None}
            if any("ImportError" in n or "ModuleNotFoundError" in n for n in names):
                return True
    return False


def test_modules_import_at_the_top_not_inside_functions():
    """Every dependency in pyproject.toml is required, so imports belong at the top of the
    module; inside a function only an optional dependency (guarded by ``except ImportError``)
    or one of LATE_BY_DESIGN, with its reason."""
    late = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        tree = ast.parse(path.read_text(encoding="utf-8"))
        parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
        for node in ast.walk(tree):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for inner in ast.walk(node):
                if not isinstance(inner, (ast.Import, ast.ImportFrom)) or _optional(inner,
                                                                                    parents):
                    continue
                names = [inner.module] if isinstance(inner, ast.ImportFrom) else [
                    a.name for a in inner.names]
                if not all((rel, name) in LATE_BY_DESIGN for name in names):
                    late.append(f"{rel}:{inner.lineno}: {ast.unparse(inner)}")
    assert not late, "imports inside function bodies:\n" + "\n".join(sorted(set(late)))
