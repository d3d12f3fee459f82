"""The package layout: the application layer lives in ``reliefops.app``; the old module
paths ``reliefops.cli`` / ``reliefops.scene`` / ``reliefops.demo`` are deprecated aliases that
warn on import, and nothing in the package (``import reliefops`` included) imports them."""

from __future__ import annotations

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
