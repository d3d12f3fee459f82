"""reliefops._cache.TensorCache: the one cache behind the cube atlas, the world normals and
the channels-last copy of a texture."""

import gc

import torch

from reliefops._cache import TensorCache


def test_hits_by_identity_version_and_extra_key():
    cache = TensorCache(4)
    source = torch.zeros(3)
    assert cache.get(source) is None
    assert cache.put(source, "value") == "value"
    assert cache.get(source) == "value"
    assert cache.get(source, ("other",)) is None  # extra key parts matter
    assert cache.get(torch.zeros(3)) is None  # an equal tensor is another source
    source.add_(1)  # in place: a new version misses
    assert cache.get(source) is None


def test_drops_dead_sources_first_then_the_oldest():
    cache = TensorCache(2)
    keep = [torch.zeros(1), torch.zeros(1)]
    gone = torch.zeros(1)
    cache.put(keep[0], 0)
    cache.put(gone, "dead")
    del gone
    gc.collect()
    cache.put(keep[1], 1)  # the dead entry goes, not the oldest live one
    assert cache.get(keep[0]) == 0 and cache.get(keep[1]) == 1
    third = torch.zeros(1)
    cache.put(third, 2)  # full of live entries: the oldest goes
    assert cache.get(keep[0]) is None
    assert cache.get(keep[1]) == 1 and cache.get(third) == 2


def test_tensor_cache_shared_by_threads():
    """Threads putting and getting at once (more sources than slots, some dying) never see
    another source's value nor fail while another thread evicts."""
    import concurrent.futures

    cache = TensorCache(3)

    def work(k: int) -> bool:
        ok = True
        for step in range(300):
            source = torch.full((2,), float(k * 1000 + step))
            cache.put(source, float(source[0]), ("x",))
            hit = cache.get(source, ("x",))
            ok &= hit is None or hit == float(source[0])
        return ok

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        assert all(pool.map(work, range(8)))
