"""The generic kernel checker (tests/checker.py) applied to every registered op."""

from __future__ import annotations

import pytest
import torch

from tests import checker
from tests.checker import float32_default_dtype  # noqa: F401 (autouse fixture)

DTYPES = [torch.float32, torch.float64]


def _case(case: checker.KernelCase) -> checker.KernelCase:
    reason = checker.skip_reason(case)
    if reason:
        pytest.skip(reason)
    return case


CASES = pytest.mark.parametrize("case", checker.CASES, ids=checker.case_ids(checker.CASES))
DTYPE = pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])


@CASES
def test_no_in_place_mutation(case):
    checker.check_no_mutation(_case(case), torch.float32)


@CASES
@DTYPE
def test_dtype_and_device_follow_the_input(case, dtype):
    checker.check_dtype_device(_case(case), dtype)


@CASES
@DTYPE
@pytest.mark.parametrize("broadcast", [False, True], ids=["B_with_B", "1_with_N"])
def test_batched_equals_looped(case, dtype, broadcast):
    checker.check_batched_equals_looped(_case(case), dtype, broadcast)


@CASES
@pytest.mark.parametrize("broadcast", [False, True], ids=["B0", "1_with_0"])
def test_empty_batch(case, broadcast):
    checker.check_empty_batch(_case(case), torch.float32, broadcast)


@CASES
@DTYPE
def test_empty_regions(case, dtype):
    checker.check_empty_semantics(_case(case), dtype)


def test_every_public_op_is_registered():
    """New ops must be added to the checker: every core op has at least one case."""
    names = {c.name.split("-")[0] for c in checker.CASES}
    for op in ("frame_coordinates", "prewarp_constants", "prewarp_coordinates", "offset_map",
               "sample_texels", "fetch_offset", "sample_offset_map", "render",
               "visible_surface", "rasterize_grid_mesh"):
        assert op in names, op


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
@CASES
def test_cuda_dtype_and_device(case):
    checker.check_dtype_device(_case(case), torch.float32, device="cuda")
