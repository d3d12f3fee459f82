"""Every example in the README and in docs/ runs as written.

The examples run from a copy of the repository's ``examples/`` folder, after
``python examples/make_assets.py`` has written the assets they read, exactly as
docs/index.md tells a user:

- each page's ```` ```python ```` blocks run in order in one namespace; the pages other than
  docs/index.md continue its quick start, as docs/index.md says, so it runs first;
- every command of the ```` ```bash ```` blocks runs in a shell, in page order (installing
  commands, ``pip install ...``, and the test suite itself are what CI already runs);
- the complete scene file of docs/scene-file.md is ``examples/scene.toml``, byte for byte.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
QUICK_START = ROOT / "docs" / "index.md"
GENERATED = {"brick_color.png", "brick_height.png", "brick_normal.png", "sky_latlong.exr",
             "demo_relief_texture.exr", "demo_object.exr"}


def code_blocks(page: Path, language: str) -> list[str]:
    """The page's fenced blocks of one language, in order."""
    return re.findall(rf"^```{language}\n(.*?)^```", page.read_text(), re.S | re.M)


def _commands(page: Path) -> list[str]:
    """The shell commands of a page's bash blocks (comments dropped, ``&&`` split)."""
    commands = []
    for block in code_blocks(page, "bash"):
        for line in block.splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            commands += [c.strip() for c in line.split("&&") if c.strip()]
    return commands


def _is_ci_itself(command: str) -> bool:
    return command.startswith("pip install") or command == "python -m pytest"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """A folder laid out like the repository root for the examples: ``examples/`` copied
    (without assets a developer may have generated) and its assets made by the script."""
    root = tmp_path_factory.mktemp("repository")
    shutil.copytree(ROOT / "examples", root / "examples",
                    ignore=lambda folder, names: [n for n in names if n in GENERATED
                                                  or n == "__pycache__"])
    subprocess.run([sys.executable, "examples/make_assets.py"], cwd=root, check=True,
                   capture_output=True, timeout=120)
    assert GENERATED <= {p.name for p in (root / "examples").iterdir()}
    return root


def test_every_page_is_checked_and_the_blocks_are_found():
    python_pages = [p.name for p in PAGES if code_blocks(p, "python")]
    assert {"index.md", "shading.md", "objects.md", "rgbd.md", "dataset.md",
            "scene-file.md", "architecture.md"} <= set(python_pages)
    assert len(code_blocks(QUICK_START, "python")) == 1
    assert "reliefops demo" in _commands(ROOT / "README.md")


@pytest.mark.parametrize("page", [p for p in PAGES if code_blocks(p, "python")],
                         ids=lambda p: p.name)
def test_python_examples_run_as_written(page, workdir, monkeypatch):
    monkeypatch.chdir(workdir)
    namespace: dict = {"__name__": "__docs__"}
    blocks = code_blocks(page, "python")
    if page != QUICK_START:
        blocks = code_blocks(QUICK_START, "python") + blocks
    for number, block in enumerate(blocks):
        exec(compile(block, f"{page.name} block {number}", "exec"), namespace)  # noqa: S102


def test_shell_examples_run_as_written(workdir):
    """Every command once, in page order (README first): later ones read earlier outputs,
    e.g. ``reliefops info reliefops_demo/...`` reads what ``reliefops demo`` wrote."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    seen: set[str] = set()
    ran = 0
    for page in PAGES:
        for command in _commands(page):
            if _is_ci_itself(command) or command in seen:
                continue
            seen.add(command)
            # The installed entry point and interpreter of this environment.
            shell = re.sub(r"^reliefops\b", f"{sys.executable} -m reliefops", command)
            shell = re.sub(r"^python\b", sys.executable, shell)
            done = subprocess.run(shell, shell=True, cwd=workdir, env=env, text=True,
                                  capture_output=True, timeout=300)
            assert done.returncode == 0, (page.name, command, done.stderr[-2000:])
            ran += 1
    assert ran >= 8


def test_the_complete_scene_file_is_the_shipped_example():
    (block,) = code_blocks(ROOT / "docs" / "scene-file.md", "toml")
    assert (ROOT / "examples" / "scene.toml").read_text() == block
