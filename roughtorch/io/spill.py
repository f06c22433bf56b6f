"""Full-size maps kept on disk while a fit runs: bounded memory for large captures.

:class:`SpilledMaps` is a mapping of map name -> ``(C, H, W)`` numpy array whose arrays live in raw
files of a folder, one per map, written band by band as the tiles of a row band finish
(:meth:`SpilledMaps.band` / :meth:`SpilledMaps.flush`) or whole by assignment; ``maps[key]`` reads a
fresh copy back (:meth:`SpilledMaps.repeat_channels`: a one-channel map read back as several).  A fit
of a 24-megapixel capture then holds its decoded inputs, two bands of maps (one being written while the
next is computed) and the map being encoded, instead of every full-size map at once (the written maps of
a 24 MP luminance capture are 17 float32 planes, 1.5 GiB).  The files go through the page cache, which the kernel can write back
and evict under memory pressure, unlike the process's own memory.

:class:`InMemoryMaps` has the same interface over plain arrays (small captures, and fits whose
post-processing edits maps in place).

Not thread-safe for concurrent writes to the same band buffer region; the fit's tiles of one band write
disjoint column ranges.  Importable without torch.

Example:
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     maps = SpilledMaps(d, height=4, width=3)
    ...     maps.allocate("roughness", 2, np.float32)
    ...     band = maps.band(0, 2)
    ...     band["roughness"][:, :, 1] = 0.5
    ...     maps.flush()
    ...     maps["roughness"][:, :, 1].tolist()
    [[0.5, 0.5, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0]]
"""
from __future__ import annotations

import os
import threading
from collections.abc import Iterator, Mapping, MutableMapping
from pathlib import Path

import numpy as np

from .memory import zeros

__all__ = ["InMemoryMaps", "SpilledMaps"]


def _pwrite_all(fd: int, a: np.ndarray, offset: int) -> None:
    view = memoryview(a).cast("B")
    while view.nbytes:
        n = os.pwrite(fd, view, offset)
        view, offset = view[n:], offset + n


class InMemoryMaps(MutableMapping):
    """Maps as plain ``(C, H, W)`` arrays; :meth:`band` returns views, so tiles write in place.

    Example:
        >>> maps = InMemoryMaps(height=2, width=2)
        >>> maps.allocate("mask", 1, np.float32)
        >>> maps.band(0, 1)["mask"][:] = 1.0
        >>> maps["mask"][0].tolist()
        [[1.0, 1.0], [0.0, 0.0]]
    """

    def __init__(self, height: int, width: int) -> None:
        self.height, self.width = int(height), int(width)
        self._arrays: dict[str, np.ndarray] = {}

    def allocate(self, key: str, channels: int, dtype) -> None:
        """A zero ``(channels, H, W)`` map."""
        self._arrays[key] = zeros((channels, self.height, self.width), dtype)  # recycled buffers (io.memory)

    def band(self, r0: int, r1: int) -> dict[str, np.ndarray]:
        """Writable ``(C, r1 - r0, W)`` views of rows ``r0:r1`` of every allocated map."""
        return {k: a[:, r0:r1] for k, a in self._arrays.items()}

    def flush(self) -> None:
        """Nothing to do: band views write the maps directly."""

    def __getitem__(self, key: str) -> np.ndarray:
        return self._arrays[key]

    def __setitem__(self, key: str, value: np.ndarray) -> None:
        self._arrays[key] = value

    def __delitem__(self, key: str) -> None:
        del self._arrays[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)


class SpilledMaps(MutableMapping):
    """Maps in raw files under ``folder`` (C-order ``(C, H, W)``, one file per map), read back on access.

    ``maps[key]`` returns a new array each time: edit it and assign it back (``maps[key] = edited``) to
    keep a change.  ``folder`` must exist; the files are removed by :meth:`clear` / ``del`` (the fit puts
    the folder in a temporary directory of its own).

    Args:
        folder: where the raw files go.
        height, width: the maps' size in pixels.

    Examples:
        >>> import tempfile
        >>> maps = SpilledMaps(tempfile.mkdtemp(), height=2, width=3)
        >>> maps.allocate("mask", 1, np.float32)
        >>> maps.band(1, 2)["mask"][:] = 1.0  # rows 1:2, written by flush
        >>> maps.flush()
        >>> maps["mask"][0].tolist(), maps.channels("mask"), sorted(p.name for p in maps.folder.iterdir())
        ([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], 1, ['mask.raw'])
    """

    def __init__(self, folder: str | Path, height: int, width: int) -> None:
        self.folder = Path(folder)
        self.height, self.width = int(height), int(width)
        self._meta: dict[str, tuple[int, np.dtype]] = {}
        self._repeat: dict[str, int] = {}
        self._pending: tuple[int, int, dict[str, np.ndarray]] | None = None
        self._writing: threading.Thread | None = None
        self._error: BaseException | None = None

    def _path(self, key: str) -> Path:
        return self.folder / f"{key}.raw"

    def allocate(self, key: str, channels: int, dtype) -> None:
        """A zero ``(channels, H, W)`` map (a sparse file of the right size)."""
        dtype = np.dtype(dtype)
        self.wait()
        with open(self._path(key), "wb") as f:
            f.truncate(channels * self.height * self.width * dtype.itemsize)
        self._meta[key] = (int(channels), dtype)
        self._repeat.pop(key, None)

    def repeat_channels(self, key: str, n: int) -> None:
        """Make the one-channel map ``key`` read back as ``n`` equal channels, without writing them: ``maps[key]``
        is then a read-only ``(n, H, W)`` broadcast of the stored plane (a luminance fit's albedo maps are
        written as R, G, B; repeating a 24 MP plane on disk cost 0.8 s and 2 x 192 MB of copies).

        Example:
            >>> import tempfile
            >>> maps = SpilledMaps(tempfile.mkdtemp(), height=1, width=2)
            >>> maps["albedo"] = np.array([[[0.25, 0.5]]], np.float32)
            >>> maps.repeat_channels("albedo", 3)
            >>> maps["albedo"].shape, maps.channels("albedo"), maps["albedo"][2].tolist()
            ((3, 1, 2), 3, [[0.25, 0.5]])
        """
        self.wait()
        if self._meta[key][0] != 1:
            raise ValueError(f"map {key!r}: repeat_channels needs one channel, it has {self._meta[key][0]}")
        self._repeat[key] = int(n)

    def band(self, r0: int, r1: int) -> dict[str, np.ndarray]:
        """Zero ``(C, r1 - r0, W)`` buffers of rows ``r0:r1`` of every map, written by :meth:`flush`."""
        if self._pending is not None:
            self.flush()
        bufs = {k: np.zeros((c, r1 - r0, self.width), dtype=dt) for k, (c, dt) in self._meta.items()}
        self._pending = (int(r0), int(r1), bufs)
        return bufs

    def flush(self) -> None:
        """Start writing the pending band (one contiguous write per map and channel) on a writer thread, and
        return: the next band is computed while this one goes to the page cache (the 24 MP fit's writes,
        1.6 s, had been serial between the bands).  At most one band is being written: a second flush, and
        every read, assignment and deletion, first waits for it (:meth:`wait`)."""
        if self._pending is None:
            return
        r0, r1, bufs = self._pending
        self._pending = None
        self.wait()
        meta = {k: self._meta[k] for k in bufs}
        self._writing = threading.Thread(target=self._write, args=(r0, bufs, meta), name="roughtorch-spill",
                                         daemon=True)
        self._writing.start()

    def wait(self) -> None:
        """Wait for the band being written, if any; raise its error (e.g. a full disk) here."""
        t, self._writing = self._writing, None
        if t is not None:
            t.join()
        err, self._error = self._error, None
        if err is not None:
            raise err

    def _write(self, r0: int, bufs: dict[str, np.ndarray], meta: dict) -> None:
        try:
            for k, buf in bufs.items():
                c, dt = meta[k]
                plane = self.height * self.width * dt.itemsize
                fd = os.open(self._path(k), os.O_WRONLY)
                try:
                    for i in range(c):
                        _pwrite_all(fd, np.ascontiguousarray(buf[i]), i * plane + r0 * self.width * dt.itemsize)
                finally:
                    os.close(fd)
        except BaseException as e:  # noqa: BLE001 -- re-raised by wait() in the caller's thread
            self._error = e

    def channels(self, key: str) -> int:
        """Number of channels of map ``key`` without reading it."""
        return self._repeat.get(key, self._meta[key][0])

    def views(self) -> Mapping[str, np.ndarray]:
        """The maps as read-only memory maps of their files (``(C, H, W)``; a repeated map broadcast), for
        readers that only look: the report's statistics, the encoder and the previews then read the page
        cache where it is instead of a copy in fresh memory (each full read of a 24 MP fit's maps had
        cost some 390k page faults), and a thumbnail touches only its rows.  Waits for the band being
        written; valid until the store changes.

        Example:
            >>> import tempfile
            >>> maps = SpilledMaps(tempfile.mkdtemp(), height=2, width=2)
            >>> maps["mask"] = np.ones((1, 2, 2), np.float32)
            >>> v = maps.views()["mask"]
            >>> v[0, 1].tolist(), v.flags.writeable
            ([1.0, 1.0], False)
        """
        self.wait()
        return _Views(self)

    def _view(self, key: str) -> np.ndarray:
        c, dt = self._meta[key]
        return self._repeated(key, np.memmap(self._path(key), dtype=dt, mode="r", shape=(c, self.height, self.width)))

    def _repeated(self, key: str, a: np.ndarray) -> np.ndarray:
        """``a`` as the ``(n, H, W)`` broadcast of :meth:`repeat_channels` when ``key`` is repeated."""
        return np.broadcast_to(a, (self._repeat[key], self.height, self.width)) if key in self._repeat else a

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._meta:
            raise KeyError(key)
        self.wait()
        c, dt = self._meta[key]
        return self._repeated(key, np.fromfile(self._path(key), dtype=dt).reshape(c, self.height, self.width))

    def __setitem__(self, key: str, value: np.ndarray) -> None:
        value = np.asarray(value)
        self.wait()
        if value.ndim != 3 or value.shape[1:] != (self.height, self.width):
            raise ValueError(f"map {key!r}: expected (C, {self.height}, {self.width}), got {value.shape}")
        np.ascontiguousarray(value).tofile(self._path(key))
        self._meta[key] = (value.shape[0], value.dtype)
        self._repeat.pop(key, None)

    def __delitem__(self, key: str) -> None:
        self.wait()
        del self._meta[key]
        self._repeat.pop(key, None)
        self._path(key).unlink(missing_ok=True)

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._meta))

    def __len__(self) -> int:
        return len(self._meta)


class _Views(Mapping):
    """:meth:`SpilledMaps.views`: read-only memory maps of a store's files, by map name."""

    def __init__(self, store: SpilledMaps) -> None:
        self._store = store

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._store._meta:
            raise KeyError(key)
        return self._store._view(key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._store)

    def __len__(self) -> int:
        return len(self._store)
