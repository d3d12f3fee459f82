"""Fuzz: every public op (types, render, render_object, warp_frame, the pre-warp, fetch,
depth and cube-map ops, the writers) with one or two arguments replaced by bad values: other
types, shapes, dtypes, NaN, negative or non-finite sizes, empty and meta tensors.
Invariant: success or a one-line ``ReliefValueError`` / ``ReliefTypeError`` /
``ReliefIOError``; no other exception, no hang, and a failed write leaves no file."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz import cases


@pytest.fixture(scope="module")
def ops_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz_ops")
    # Every op once, untimed, before any case runs under the hang deadline: on a cold numba
    # cache (a fresh clone in CI) the first call of a compiled engine compiles it, which
    # can take longer than the deadline and would be judged a hang.
    for fn, kwargs in cases.op_specs(cases._valid(), folder).values():
        fn(**kwargs)
    return folder


def test_every_op_spec_succeeds_with_its_valid_arguments(ops_dir):
    for name, (fn, kwargs) in cases.op_specs(cases._valid(), ops_dir).items():
        outcome = cases.classify(lambda fn=fn, kwargs=kwargs: fn(**kwargs))
        assert outcome.detail == "ok", (name, outcome.detail)


@cases.fuzz_settings(scale=3.0)
@given(rng=st.randoms(use_true_random=False))
def test_public_ops_on_bad_arguments(rng, ops_dir):
    name, outcome = cases.op_case(rng, ops_dir)
    assert outcome.clean, (name, outcome.detail)
