"""Shared test setup: the repository root on ``sys.path``, so tests import the shared ground
truth as ``tests.groundtruth`` / ``tests.scenes`` however pytest is started."""

from __future__ import annotations

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parent.parent)
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
