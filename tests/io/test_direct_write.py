"""roughtorch.io.direct_write: a file written front to back past the page cache, with the same bytes.

Sizes around the block (4096) and the buffer cover the padded last block and the cut to size; ``direct=False``
and a refused ``O_DIRECT`` (simulated) cover the page-cache path.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from roughtorch.io import direct_write
from roughtorch.io.direct_write import DirectFile


@pytest.mark.parametrize("size", [0, 1, 4095, 4096, 4097, 3 * 8192 + 13])
@pytest.mark.parametrize("direct", [True, False])
def test_bytes_and_size(tmp_path, size, direct, monkeypatch):
    monkeypatch.setattr(direct_write, "BUFFER_BYTES", 8192)
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8)
    p = tmp_path / "f.bin"
    p.write_bytes(b"x" * 50000)  # an existing, longer file is replaced
    with DirectFile(p, direct=direct) as f:
        assert f.direct is False or direct
        for a in range(0, size, 1000):  # pieces that cross blocks and buffers
            f.write(data[a:a + 1000])
    assert p.read_bytes() == data.tobytes()


def test_refused_direct_io_falls_back(tmp_path, monkeypatch):
    """A file system that refuses ``O_DIRECT`` on the first write (EINVAL) gets the same bytes through the
    page cache."""
    calls = []
    real = os.pwrite

    def pwrite(fd, data, off):
        if not calls:
            calls.append(off)
            raise OSError(22, "Invalid argument")
        return real(fd, data, off)

    with DirectFile(tmp_path / "probe.bin") as probe:
        supported = probe.direct  # where the test's file system refuses O_DIRECT at open, nothing to refuse later
    monkeypatch.setattr(direct_write, "BUFFER_BYTES", 8192)
    monkeypatch.setattr(direct_write.os, "pwrite", pwrite if supported else real)
    data = bytes(range(256)) * 100
    with DirectFile(tmp_path / "f.bin") as f:
        f.write(data)
    assert calls == ([0] if supported else []) and not f.direct
    assert (tmp_path / "f.bin").read_bytes() == data


def test_refused_at_open_falls_back(tmp_path, monkeypatch):
    real = os.open

    def open_(path, flags, *a):
        if flags & getattr(os, "O_DIRECT", 0):
            raise OSError(22, "Invalid argument")
        return real(path, flags, *a)

    monkeypatch.setattr(direct_write.os, "open", open_)
    with DirectFile(tmp_path / "f.bin") as f:
        f.write(b"abc" * 5000)
    assert not f.direct and (tmp_path / "f.bin").read_bytes() == b"abc" * 5000


def test_error_inside_leaves_the_rest_unwritten(tmp_path):
    p = tmp_path / "f.bin"
    with pytest.raises(RuntimeError):
        with DirectFile(p) as f:
            f.write(b"abc")
            raise RuntimeError("stop")
    assert p.read_bytes() == b""  # the buffered bytes are not written; the caller removes the file


def test_network_file_systems_are_written_through_the_page_cache(tmp_path, monkeypatch):
    """``O_DIRECT`` only on local disk file systems: on a network share each write would wait on the server."""
    monkeypatch.setattr(direct_write, "file_system", lambda path: "nfs4")
    with DirectFile(tmp_path / "f.bin") as f:
        f.write(b"abc" * 3000)
    assert not f.direct and (tmp_path / "f.bin").read_bytes() == b"abc" * 3000


def test_file_system_is_the_longest_mount_point(tmp_path, monkeypatch):
    mounts = tmp_path / "mounts"
    mounts.write_text("/dev/vda / ext4 rw 0 0\ntmpfs /dev/shm tmpfs rw 0 0\nserver:/x /mnt/my\\040share nfs4 rw 0 0\n")
    real = open

    def fake_open(path, *a, **k):
        return real(mounts, *a, **k) if path == "/proc/self/mounts" else real(path, *a, **k)

    monkeypatch.setattr("builtins.open", fake_open)
    monkeypatch.setattr(direct_write.os.path, "realpath", lambda p: str(p))
    assert direct_write.file_system("/work/x") == "ext4"
    assert direct_write.file_system("/dev/shm/a") == "tmpfs"
    assert direct_write.file_system("/dev/shmx") == "ext4"  # a prefix of the name is not the mount point
    assert direct_write.file_system("/mnt/my share/f.exr") == "nfs4"
