"""Fuzz: the scene-file parser (``parse_scene``; ``parse_dataset`` for examples/dataset.toml)
on random TOML trees and on mutations of the documented examples.  Invariant: success or a
one-line ``SceneError`` (a ``DatasetError``: one line per problem); never another exception
or a hang."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz import cases


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """A folder holding the files the scenes name (one for all examples of a test)."""
    return cases.scene_folder(tmp_path_factory.mktemp("fuzz_scene"))


def test_the_documented_examples_parse_as_they_are(scene_dir):
    examples = cases.documented_examples()
    assert len(examples) >= 2
    for parser, text in examples:
        outcome = cases._parse_in(scene_dir, text, parser)
        assert outcome.clean and outcome.detail == "ok", (parser, outcome.detail)


@cases.fuzz_settings(scale=2.0)
@given(rng=st.randoms(use_true_random=False))
def test_random_scene_trees(rng, scene_dir):
    outcome = cases.scene_tree_case(rng, scene_dir)
    assert outcome.clean, outcome.detail


@cases.fuzz_settings(scale=2.0)
@given(rng=st.randoms(use_true_random=False))
def test_mutated_documented_examples(rng, scene_dir):
    outcome = cases.scene_mutation_case(rng, scene_dir)
    assert outcome.clean, outcome.detail
