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

# The fuzz suite (tests/fuzz, issue 14) takes its own profile of the same name: "fuzz-ci", a
# fixed derandomised set that keeps the whole suite under ~40 s on two cores, by default;
# "fuzz-long" (HYPOTHESIS_PROFILE=long) draws twenty times as many fresh cases.  Each test
# scales max_examples by its cost (tests/fuzz/cases.py: fuzz_settings).  The deadline is a
# backstop: every case also runs under the fuzz harness's own hang timer (20 s) or, for file
# loads, in a worker process that is killed past it.
settings.register_profile("fuzz-ci", max_examples=100, derandomize=True, deadline=60_000,
                          print_blob=True, database=None)
settings.register_profile("fuzz-long", max_examples=2000, deadline=60_000, print_blob=True)
