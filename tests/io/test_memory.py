"""roughtorch.io.memory: large arrays on anonymous mappings, recycled within a fit."""
from __future__ import annotations

import mmap

import numpy as np

from roughtorch.io.memory import MAPPED_MIN_BYTES, zeros


def _backing(a: np.ndarray):
    while isinstance(a, np.ndarray) and a.base is not None:
        a = a.base
    return a.obj if isinstance(a, memoryview) else a


def test_small_arrays_are_plain_numpy():
    a = zeros((3, 5), np.int32)
    assert a.shape == (3, 5) and a.dtype == np.int32 and not a.any()
    assert not isinstance(_backing(a), mmap.mmap)


def test_large_arrays_are_zeroed_writable_and_mapped():
    n = MAPPED_MIN_BYTES // 4 + 123  # just over the threshold, not a multiple of the page size
    a = zeros((n,), np.float32)
    assert a.shape == (n,) and a.dtype == np.float32 and a.flags.writeable and a.flags.c_contiguous
    assert not a.any()
    a[:] = 2.5
    assert float(a.sum(dtype=np.float64)) == 2.5 * n
    assert isinstance(_backing(a), mmap.mmap)
    b = zeros((2, 3, 1024, 1024), np.float32)  # multi-dimensional shapes, reshaped views
    b[1, 2, -1, -1] = 1.0
    assert b.shape == (2, 3, 1024, 1024) and float(b.sum()) == 1.0


# ------------------------------------------------------------------------------------------ recycling
import pytest  # noqa: E402

from roughtorch.io import memory  # noqa: E402
from roughtorch.io.memory import empty, recycling, release  # noqa: E402


@pytest.fixture
def mapped():
    return MAPPED_MIN_BYTES // 4  # float32 elements of the smallest mapped array


def test_released_buffers_serve_the_next_allocation_of_their_size_zeroed(mapped):
    with recycling():
        a = zeros((mapped,), np.float32)
        a[:] = 7.0
        address = a.ctypes.data
        release(a)
        del a
        b = zeros((mapped,), np.float32)
        assert b.ctypes.data == address and not b.any()  # the same pages, zeroed
        b[:] = 3.0
        release(b)
        del b
        c = empty((2, mapped // 2), np.float32)  # same size, another shape: the same buffer, old values kept
        assert c.ctypes.data == address and float(c[1, -1]) == 3.0
        d = zeros((mapped + 1024,), np.float32)  # another size: a new mapping
        assert d.ctypes.data != address
    assert memory._POOL.held == 0


def test_release_outside_recycling_or_of_a_partial_view_keeps_nothing(mapped):
    a = zeros((mapped,), np.float32)
    release(a)  # outside recycling(): the memory goes back to the system as usual
    assert memory._POOL.held == 0
    with recycling():
        release(a[: mapped // 2])  # a view of part of the mapping is never taken
        release(np.zeros(mapped, np.float32))  # nor numpy's own memory
        assert memory._POOL.held == 0
        with recycling():  # nested: the pool lives until the outermost exits
            release(a)
        assert memory._POOL.held == a.nbytes
    assert memory._POOL.held == 0


def test_the_pool_holds_at_most_its_cap(mapped):
    with recycling(cap_bytes=MAPPED_MIN_BYTES):
        bufs = [zeros((mapped,), np.float32) for _ in range(3)]
        for b in bufs:
            release(b)
        assert memory._POOL.held == MAPPED_MIN_BYTES  # one buffer kept, two returned to the system


def test_a_fit_that_recycles_its_image_buffers_writes_the_same_responses(mapped, tmp_path, monkeypatch):
    from roughtorch.io.capture import load_capture
    from roughtorch.io.exr import write_exr
    from roughtorch.io.responses import load_responses
    from roughtorch.sim import example_capture

    # the example capture's images replaced by larger noisy ones, mapped at this test's threshold:
    # 18 images of (3, 512, 64) float32 = 384 KiB each
    monkeypatch.setattr(memory, "MAPPED_MIN_BYTES", 1 << 16)
    cap = load_capture(example_capture(tmp_path / "cap"))
    rng = np.random.default_rng(0)
    for e in cap.images:
        write_exr(e.file, rng.uniform(0.1, 1.0, (3, 512, 64)).astype(np.float32))
    cap = load_capture(_resized(cap.path, 64, 512))
    plain = load_responses(cap, prefetch=False)
    with recycling():
        recycled = load_responses(cap, prefetch=True)
        assert memory._POOL.held > 0  # the decoded images' buffers were handed back
    np.testing.assert_array_equal(plain.specular, recycled.specular)
    np.testing.assert_array_equal(plain.diffuse, recycled.diffuse)


def _resized(path, width: int, height: int):
    import json

    m = json.loads(path.read_text())
    m["camera"]["width"], m["camera"]["height"] = width, height
    m.pop("mask", None)
    path.write_text(json.dumps(m))
    return path
