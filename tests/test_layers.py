"""The package's import layers: the objects package sits above the renderer, which sits above
the types, ops and engines; no module imports back up, and the objects package imports at
module level only (an import in a function body would hide a cycle instead of fixing it)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "reliefops"
LOWER = [ROOT / "types.py", ROOT / "render.py", *sorted((ROOT / "ops").glob("*.py")),
         *sorted((ROOT / "engines").glob("*.py"))]


def _imports(path: Path) -> list[tuple[str, bool]]:
    """``(module, at_module_level)`` of every import statement in ``path``."""
    tree = ast.parse(path.read_text())
    top = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, id(node) in top) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            found.append((node.module, id(node) in top))
    return found


@pytest.mark.parametrize("path", LOWER, ids=lambda p: str(p.relative_to(ROOT)))
def test_lower_layers_do_not_import_objects(path):
    assert not [m for m, _ in _imports(path) if m.startswith("reliefops.objects")]


@pytest.mark.parametrize("path", sorted((ROOT / "objects").glob("*.py")), ids=lambda p: p.name)
def test_objects_import_at_module_level(path):
    assert [m for m, top in _imports(path) if not top] == []
