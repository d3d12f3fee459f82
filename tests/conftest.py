"""Shared test setup: the repository root on ``sys.path``, so tests import the shared ground
truth as ``tests.groundtruth`` / ``tests.scenes`` however pytest is started."""

from __future__ import annotations

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parent.parent)
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

# Property-based tests (tests/test_properties.py): CI runs a fixed, derandomised profile of
# 300 examples per test; `HYPOTHESIS_PROFILE=long python -m pytest tests/test_properties.py`
# draws 3000 fresh ones.
import os  # noqa: E402

from hypothesis import settings  # noqa: E402

settings.register_profile("ci", max_examples=300, derandomize=True, deadline=None,
                          print_blob=True)
settings.register_profile("long", max_examples=3000, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
