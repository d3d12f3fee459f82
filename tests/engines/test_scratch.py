"""The kernels' scratch kept between calls (``reliefops.engines._scratch``)."""

from __future__ import annotations

import numpy as np

from reliefops.engines._scratch import ScratchPool


def test_a_pool_hands_back_what_was_given_for_the_same_key_only():
    made = []

    def make(key):
        made.append(key)
        return np.zeros(key)

    pool = ScratchPool(make, keep=2)
    a = pool.take((2, 3))
    pool.give((2, 3), a)
    assert pool.take((3, 2)) is not a  # another key: made anew
    assert pool.take((2, 3)) is a  # the same key: the given item
    assert pool.take((2, 3)) is not a  # taken: not handed out twice
    assert made == [(2, 3), (3, 2), (2, 3)]


def test_a_pool_keeps_the_most_recently_given():
    pool = ScratchPool(lambda key: object(), keep=2)
    items = [pool.take(k) for k in (1, 2, 3)]
    for key, item in zip((1, 2, 3), items, strict=True):
        pool.give(key, item)
    assert pool.take(3) is items[2] and pool.take(2) is items[1]
    assert pool.take(1) is not items[0]  # dropped: past keep
