"""Full-size maps kept on disk while a fit runs: bounded memory for large captures.

:class:`SpilledMaps` is a mapping of map name -> ``(C, H, W)`` numpy array whose arrays live in files
of a folder, one per map (a named float32 map as its uncompressed OpenEXR output file, others raw),
written band by band as the tiles of a row band finish (:meth:`SpilledMaps.band` /
:meth:`SpilledMaps.flush`) or whole by assignment; ``maps[key]`` reads a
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

from .atomic import pwrite_all
from .exr_scanlines import ScanlineLayout
from .memory import zeros

__all__ = ["InMemoryMaps", "ReusedMaps", "SpilledMaps"]


class _PlanarLayout:
    """A raw ``(C, H, W)`` C-order file (maps without channel names, and non-float32 maps such as ``reason``)."""

    suffix = ".raw"

    def __init__(self, height: int, width: int, channels: int, dtype: np.dtype) -> None:
        self.height, self.width, self.count, self.dtype = height, width, channels, np.dtype(dtype)

    def create(self, path: Path) -> None:
        with open(path, "wb") as f:  # a sparse file of the right size: zero until written
            f.truncate(self.count * self.height * self.width * self.dtype.itemsize)

    def write_rows(self, path: Path, y0: int, data: np.ndarray) -> None:
        plane = self.height * self.width * self.dtype.itemsize
        fd = os.open(path, os.O_WRONLY)
        try:
            for i in range(self.count):  # one contiguous write per channel
                pwrite_all(fd, np.ascontiguousarray(data[i], dtype=self.dtype),
                           i * plane + y0 * self.width * self.dtype.itemsize)
        finally:
            os.close(fd)

    def view(self, path: Path) -> np.ndarray:
        return np.memmap(path, dtype=self.dtype, mode="r", shape=(self.count, self.height, self.width))


class _ExrLayout(ScanlineLayout):
    """A float32 map stored as the uncompressed OpenEXR file of its output channels
    (:class:`~roughtorch.io.exr_scanlines.ScanlineLayout`).  ``planes=1`` with several channels: the map is
    one plane written as every channel (a luminance fit's albedo, whose output is R, G, B), read back as a
    broadcast of the first."""

    suffix = ".exr"
    dtype = np.dtype(np.float32)

    def __init__(self, height: int, width: int, channels, planes: int | None = None) -> None:
        super().__init__(height, width, channels)
        self.count = len(self.channels) if planes is None else int(planes)  # planes of a band buffer

    def write_rows(self, path, y0: int, data: np.ndarray) -> None:
        if self.count != len(self.channels):
            data = np.broadcast_to(data, (len(self.channels),) + data.shape[1:])
        super().write_rows(path, y0, data)

    def view(self, path) -> np.ndarray:
        v = super().view(path)
        return np.broadcast_to(v[:1], v.shape) if self.count != len(self.channels) else v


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

    def allocate(self, key: str, channels: int, dtype, names: tuple[str, ...] | None = None) -> None:
        """A zero ``(channels, H, W)`` map (``names``: as for :meth:`SpilledMaps.allocate`, unused here)."""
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


class ReusedMaps(InMemoryMaps):
    """:class:`InMemoryMaps` laid over memory that is no longer needed once its rows are fitted: the fit's
    decoded responses (``pools`` of ``(Q, H, W)`` float32 planes, e.g. ``specular.reshape(P * C, H, W)``).

    A map of ``channels`` planes takes the next ``channels`` unused planes of the first pool that has them
    (an int32 map, ``reason``, as an int32 view), else fresh memory.  A fit reads the responses of a tile and
    then writes that tile's maps over the same pixels, so no map needs memory of its own: a 24 MP luminance
    fit's 18 map planes fit in its 18 response planes (fresh pages for its 1.6 GB of maps, or page cache to
    spill them, had cost 4-10 s of kernel time on the project's machines, README 'Benchmarks').

    The maps are **not zeroed**: whoever fills them writes every pixel of every map
    (:class:`~roughtorch.pipeline.TiledFit` does, tile by tile), and the pools' contents are gone.

    Example:
        >>> pool = np.full((3, 2, 2), 7.0, np.float32)  # three planes of consumed inputs
        >>> maps = ReusedMaps(2, 2, [pool])
        >>> maps.allocate("roughness", 2, np.float32); maps.allocate("reason", 1, np.int32)
        >>> maps.allocate("mask", 1, np.float32)  # no plane left: fresh zeros
        >>> np.shares_memory(maps["roughness"], pool), maps["reason"].dtype, np.shares_memory(maps["mask"], pool)
        (True, dtype('int32'), False)
    """

    def __init__(self, height: int, width: int, pools) -> None:
        super().__init__(height, width)
        self._pools = [[p, 0] for p in pools if p.ndim == 3 and p.shape[1:] == (self.height, self.width)
                       and p.dtype.itemsize == 4 and p.flags.c_contiguous and p.flags.writeable]

    def allocate(self, key: str, channels: int, dtype, names: tuple[str, ...] | None = None) -> None:
        """``channels`` unused pool planes for map ``key`` (class docstring), else a zero map."""
        dtype = np.dtype(dtype)
        if dtype.itemsize == 4:
            for slot in self._pools:
                pool, used = slot
                if pool.shape[0] - used >= channels:
                    planes = pool[used:used + channels]
                    self._arrays[key] = planes if planes.dtype == dtype else planes.view(dtype)
                    slot[1] = used + channels
                    return
        super().allocate(key, channels, dtype, names)


class SpilledMaps(MutableMapping):
    """Maps in files under ``folder``, one per map, read back on access.

    A float32 map allocated with its channel names (``allocate(..., names=)``) is stored as the uncompressed
    OpenEXR file of those channels (:class:`~roughtorch.io.exr_scanlines.ScanlineLayout`; ``key.exr``): once
    every row is written, :meth:`exr_file` gives it to the encoder, which links it into the output instead
    of encoding the map again (the 24 MP fit wrote its 1.5 GB of maps twice).  Other maps (``reason``, maps
    assigned whole without names) are raw C-order ``(C, H, W)`` files (``key.raw``).

    ``maps[key]`` returns a new array each time: edit it and assign it back (``maps[key] = edited``) to
    keep a change.  ``folder`` must exist; the files are removed by :meth:`clear` / ``del`` (the fit puts
    the folder in a temporary directory of its own).

    Args:
        folder: where the files go.
        height, width: the maps' size in pixels.

    Examples:
        >>> import tempfile
        >>> maps = SpilledMaps(tempfile.mkdtemp(), height=2, width=3)
        >>> maps.allocate("mask", 1, np.float32, names=("Y",))
        >>> maps.allocate("reason", 1, np.int32)
        >>> maps.band(1, 2)["mask"][:] = 1.0  # rows 1:2, written by flush
        >>> maps.flush()
        >>> maps["mask"][0].tolist(), maps.channels("mask"), sorted(p.name for p in maps.folder.iterdir())
        ([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], 1, ['mask.exr', 'reason.raw'])
        >>> maps.exr_file("mask", ("Y",)) is None  # row 0 was never written
        True
    """

    def __init__(self, folder: str | Path, height: int, width: int) -> None:
        self.folder = Path(folder)
        self.height, self.width = int(height), int(width)
        self._layout: dict[str, _PlanarLayout | _ExrLayout] = {}
        self._rows: dict[str, np.ndarray] = {}  # rows written, per map stored as OpenEXR
        self._repeat: dict[str, int] = {}
        self._pending: tuple[int, int, dict[str, np.ndarray], dict[str, np.ndarray]] | None = None
        self._writing: threading.Thread | None = None
        self._error: BaseException | None = None
        self._buffers: list[dict[str, np.ndarray]] = []  # the two sets of band buffers, reused
        self._busy: dict[str, np.ndarray] | None = None  # the set the writer thread holds

    def _path(self, key: str) -> Path:
        return self.folder / f"{key}{self._layout[key].suffix}"

    def _store_as(self, key: str, layout: _PlanarLayout | _ExrLayout) -> None:
        if key in self._layout:
            self._path(key).unlink(missing_ok=True)
        self._layout[key] = layout
        self._repeat.pop(key, None)
        self._rows.pop(key, None)
        if isinstance(layout, _ExrLayout):
            self._rows[key] = np.zeros(self.height, dtype=bool)
        layout.create(self._path(key))

    def allocate(self, key: str, channels: int, dtype, names: tuple[str, ...] | None = None) -> None:
        """A zero ``(channels, H, W)`` map; float32 with ``names`` (one per channel, in the map's order, that a
        strided view can express: sorted or reverse-sorted, e.g. R, G, B): stored as that OpenEXR file.  A
        one-channel map with several ``names`` is written as each of them and reads back as that many equal
        channels (as after :meth:`repeat_channels`, but its file is the output)."""
        dtype = np.dtype(dtype)
        self.wait()
        self._buffers.clear()
        if names is not None and dtype == np.float32 and (len(names) == channels or channels == 1):
            layout = _ExrLayout(self.height, self.width, names, planes=channels)
            if layout.viewable:
                self._store_as(key, layout)
                return
        self._store_as(key, _PlanarLayout(self.height, self.width, int(channels), dtype))

    def exr_file(self, key: str, names: tuple[str, ...]) -> Path | None:
        """The file of map ``key`` if it is already the uncompressed OpenEXR file of channels ``names`` (every
        row written, not repeated), else None: the encoder may then link it instead of encoding the map."""
        self.wait()
        layout = self._layout.get(key)
        if (not isinstance(layout, _ExrLayout) or layout.channels != tuple(names) or key in self._repeat
                or not bool(self._rows[key].all())):
            return None
        return self._path(key)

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
        layout = self._layout[key]
        if isinstance(layout, _ExrLayout) and layout.count == 1 and len(layout.channels) == n:
            return  # already one plane stored as n channels
        if layout.count != 1:
            raise ValueError(f"map {key!r}: repeat_channels needs one channel, it has {layout.count}")
        self._repeat[key] = int(n)

    def band(self, r0: int, r1: int) -> dict[str, np.ndarray]:
        """Zero ``(C, r1 - r0, W)`` buffers of rows ``r0:r1`` of every map, written by :meth:`flush`.

        Two sets of buffers serve the bands in turn (one is filled while the writer thread writes the
        other), so their pages are touched once per fit, not once per band (fresh zeroed buffers cost a
        24 MP fit some 400k page faults)."""
        if self._pending is not None:
            self.flush()
        h = int(r1) - int(r0)
        free = [b for b in self._buffers if b is not self._busy and all(a.shape[1] >= h for a in b.values())]
        if free:
            owner = free[0]
            bufs = {k: a[:, :h] for k, a in owner.items()}
            for a in bufs.values():
                a.fill(0)
        else:
            owner = {k: np.zeros((lay.count, h, self.width), dtype=lay.dtype) for k, lay in self._layout.items()}
            if len(self._buffers) < 2:
                self._buffers.append(owner)
            bufs = dict(owner)
        self._pending = (int(r0), int(r1), bufs, owner)
        return bufs

    def flush(self) -> None:
        """Start writing the pending band (one contiguous write per map, or per channel of a raw map) on a
        writer thread, and return: the next band is computed while this one goes to the page cache (the
        24 MP fit's writes, 1.6 s, had been serial between the bands).  At most one band is being written: a
        second flush, and every read, assignment and deletion, first waits for it (:meth:`wait`)."""
        if self._pending is None:
            return
        r0, r1, bufs, owner = self._pending
        self._pending = None
        self.wait()
        self._busy = owner
        jobs = [(self._layout[k], self._path(k), self._rows.get(k), buf) for k, buf in bufs.items()]
        self._writing = threading.Thread(target=self._write, args=(r0, r1, jobs), name="roughtorch-spill",
                                         daemon=True)
        self._writing.start()

    def wait(self) -> None:
        """Wait for the band being written, if any; raise its error (e.g. a full disk) here."""
        t, self._writing = self._writing, None
        if t is not None:
            t.join()
        self._busy = None
        err, self._error = self._error, None
        if err is not None:
            raise err

    def _write(self, r0: int, r1: int, jobs: list) -> None:
        try:
            for layout, path, rows, buf in jobs:
                layout.write_rows(path, r0, buf)
                if rows is not None:
                    rows[r0:r1] = True
        except BaseException as e:  # noqa: BLE001 -- re-raised by wait() in the caller's thread
            self._error = e

    def channels(self, key: str) -> int:
        """Number of channels of map ``key`` without reading it."""
        layout = self._layout[key]
        return self._repeat.get(key, len(layout.channels) if isinstance(layout, _ExrLayout) else layout.count)

    def views(self) -> Mapping[str, np.ndarray]:
        """The maps as read-only memory maps of their files (``(C, H, W)``, strided for an OpenEXR file; a
        repeated map broadcast), for readers that only look: the report's statistics, the encoder and the
        previews then read the page cache where it is instead of a copy in fresh memory (each full read of
        a 24 MP fit's maps had cost some 390k page faults), and a thumbnail touches only its rows.  Waits
        for the band being written; valid until the store changes.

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
        return self._repeated(key, self._layout[key].view(self._path(key)))

    def _repeated(self, key: str, a: np.ndarray) -> np.ndarray:
        """``a`` as the ``(n, H, W)`` broadcast of :meth:`repeat_channels` when ``key`` is repeated."""
        return np.broadcast_to(a, (self._repeat[key], self.height, self.width)) if key in self._repeat else a

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._layout:
            raise KeyError(key)
        self.wait()
        v = self._view(key)
        if v.shape[0] > 1 and v.strides[0] == 0:  # one plane read as every channel (stored so, or repeated):
            return np.broadcast_to(np.array(v[:1], order="C"), v.shape)  # a read-only broadcast of its copy
        return np.array(v, order="C")  # a fresh C-order copy

    def __setitem__(self, key: str, value: np.ndarray) -> None:
        value = np.asarray(value)
        self.wait()
        if value.ndim != 3 or value.shape[1:] != (self.height, self.width):
            raise ValueError(f"map {key!r}: expected (C, {self.height}, {self.width}), got {value.shape}")
        old = self._layout.get(key)
        self._buffers.clear()
        if isinstance(old, _ExrLayout) and value.shape[0] == len(old.channels) and value.dtype == np.float32:
            layout: _PlanarLayout | _ExrLayout = _ExrLayout(self.height, self.width, old.channels)  # same names
        else:
            layout = _PlanarLayout(self.height, self.width, value.shape[0], value.dtype)
        self._store_as(key, layout)
        layout.write_rows(self._path(key), 0, value)
        if key in self._rows:
            self._rows[key][:] = True

    def __delitem__(self, key: str) -> None:
        self.wait()
        path = self._path(key)
        del self._layout[key]
        self._repeat.pop(key, None)
        self._rows.pop(key, None)
        self._buffers.clear()
        path.unlink(missing_ok=True)

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._layout))

    def __len__(self) -> int:
        return len(self._layout)


class _Views(Mapping):
    """:meth:`SpilledMaps.views`: read-only memory maps of a store's files, by map name."""

    def __init__(self, store: SpilledMaps) -> None:
        self._store = store

    def exr_file(self, key: str, names: tuple[str, ...]) -> Path | None:
        """:meth:`SpilledMaps.exr_file` of the store."""
        return self._store.exr_file(key, names)

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._store._layout:
            raise KeyError(key)
        return self._store._view(key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._store)

    def __len__(self) -> int:
        return len(self._store)
