"""Decode a capture's images ahead of their use, in a background thread, within a memory budget.

The image decoders (OpenEXR, libpng through zlib, rawpy) release the GIL while they work, so a thread that
decodes image ``i + 1`` overlaps with whatever the caller does with image ``i`` (HDR merge, polarization
separation: numpy, single-threaded) and, started early by the command line, with importing torch
(``roughtorch fit``: about 1.5 s on the project's 2-core machines).  The result is the same images in the
same order with the same errors: an image that fails to decode raises its :class:`~roughtorch.errors.ImageReadError`
when it is asked for, not before.

:class:`ImagePrefetcher` holds at most ``budget_bytes`` of decoded, not yet taken images (always at least
the one being waited for), so the peak memory of a load grows by at most the budget.  A request that is not
the next one of its plan (a dark frame, a mask, images asked for out of order) is decoded on the spot.

:func:`start` begins prefetching a capture folder's images before the caller has loaded anything heavy and
keeps the prefetcher for :func:`claim`, which hands it to the first loader of the same capture (the images,
in the same order); :func:`discard` stops one nobody claimed.  Importable without torch.

One caveat: decoders that print diagnostics are run with the process's stdout/stderr captured
(:func:`roughtorch.io.common.captured_output`), so text another thread writes to them during a decode lands
in that capture.  The loader takes :func:`~roughtorch.io.common.output_lock` around its own output (the
progress bar) while a prefetcher runs.
"""
from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from .common import Image
from .images import read_image

__all__ = ["PREFETCH_BYTES", "ImagePrefetcher", "start", "claim", "discard"]

PREFETCH_BYTES = 256 << 20
"""Default budget of decoded images held ahead of use (256 MiB: 5 RGB 2064² float32 images, 2 of 24 MP Y)."""

Plan = Sequence[tuple[Path, str]]


class ImagePrefetcher:
    """Decode ``plan``'s images (``(path, field)`` pairs, in order) in a background thread.

    Args:
        plan: the images in the order :meth:`get` will ask for them; ``field`` is the manifest field named
            in errors (e.g. ``images[3].file``).
        budget_bytes: decoded bytes held ahead of use (module docstring).
        read: the decoder, ``read(path, field=...) -> Image`` (:func:`roughtorch.io.images.read_image`).

    Use it as a context manager (or call :meth:`close`): leaving stops the thread and drops what it holds.

    Example:
        >>> import tempfile
        >>> import numpy as np
        >>> from roughtorch.io.exr import write_exr
        >>> d = Path(tempfile.mkdtemp())
        >>> for i in range(3):
        ...     write_exr(d / f"{i}.exr", np.full((1, 2, 2), float(i), np.float32), ("Y",))
        >>> plan = [(d / f"{i}.exr", f"images[{i}].file") for i in range(3)]
        >>> with ImagePrefetcher(plan) as pre:
        ...     [float(pre.get(p, f).data[0, 0, 0]) for p, f in plan]
        [0.0, 1.0, 2.0]
    """

    def __init__(self, plan: Plan, *, budget_bytes: int = PREFETCH_BYTES,
                 read: Callable[..., Image] = read_image) -> None:
        self.plan = [(Path(p), f) for p, f in plan]
        self.budget_bytes = int(budget_bytes)
        self._read = read
        self._cond = threading.Condition()
        self._ready: dict[int, Image | BaseException] = {}
        self._held = 0
        self._size = 0  # bytes of the last decoded image: the next one is assumed as large
        self._next = 0  # index of the next image get() hands out
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="roughtorch-prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for i, (path, fld) in enumerate(self.plan):
            with self._cond:
                # decode ahead while the next image fits the budget; the one get() waits for is always decoded
                while not self._closed and i > self._next and self._held + self._size > self.budget_bytes:
                    self._cond.wait()
                if self._closed:
                    return
            try:
                item: Image | BaseException = self._read(path, field=fld)
                size = item.data.nbytes
            except BaseException as e:  # re-raised in get(), in the caller's thread and order
                item, size = e, 0
            with self._cond:
                if self._closed:
                    return
                self._ready[i] = item
                self._held += size
                self._size = max(self._size, size)
                self._cond.notify_all()

    def get(self, path: str | Path, field: str) -> Image:
        """The decoded image ``path`` (waits for it); decoded on the spot when it is not the plan's next."""
        path = Path(path)
        with self._cond:
            i = self._next
            if self._closed or i >= len(self.plan) or self.plan[i] != (path, field):
                expected = False
            else:
                expected = True
                self._next += 1
                self._cond.notify_all()
                while i not in self._ready:
                    self._cond.wait()
                item = self._ready.pop(i)
                if isinstance(item, Image):
                    self._held -= item.data.nbytes
        if not expected:
            return self._read(path, field=field)
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        """Stop decoding and drop the images not taken (waits for the decode in progress, if any)."""
        with self._cond:
            self._closed = True
            self._ready.clear()
            self._held = 0
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join()

    @property
    def running(self) -> bool:
        """True while images remain to be taken and the prefetcher is open."""
        return not self._closed and self._next < len(self.plan)

    def __enter__(self) -> ImagePrefetcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def capture_plan(capture) -> list[tuple[Path, str]]:
    """The ``(file, field)`` of every image of a :class:`~roughtorch.io.capture.Capture`, in the order
    :func:`roughtorch.io.responses.load_responses` reads them (conditions, then polarization groups, then
    exposures).

    Example:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.sim import example_capture
        >>> plan = capture_plan(load_capture(example_capture()))
        >>> len(plan), [f for _, f in plan[:2]]  # a condition's polarization groups in the loader's order
        (18, ['images[1].file', 'images[0].file'])
    """
    return [(Path(e.file), f"{e.field}.file") for c in capture.conditions for g in c.groups for e in g.entries]


_STARTED: dict[Path, ImagePrefetcher] = {}
_STARTED_LOCK = threading.Lock()


def start(capture_dir: str | Path, *, budget_bytes: int = PREFETCH_BYTES) -> bool:
    """Start prefetching the images of the capture at ``capture_dir`` (folder or ``capture.json``) for a
    later :func:`claim`.  Returns False, doing nothing, when the capture does not load (its loader will
    report why) or a prefetcher for it is already running.

    Example:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.sim import example_capture
        >>> path = example_capture()
        >>> start(path.parent), start("/nonexistent")
        (True, False)
        >>> pre = claim(load_capture(path))
        >>> pre.running, claim(load_capture(path))  # claimed once
        (True, None)
        >>> pre.close()
    """
    from .capture import load_capture  # the manifest parser: no image is read

    try:
        cap = load_capture(capture_dir, build_camera=False)  # no camera module: torch is not imported
    except Exception:  # bad input: the real load reports it, with its one-line error
        return False
    key = Path(cap.path).resolve()
    with _STARTED_LOCK:
        if key in _STARTED:
            return False
        _STARTED[key] = ImagePrefetcher(capture_plan(cap), budget_bytes=budget_bytes)
    return True


def claim(capture) -> ImagePrefetcher | None:
    """The prefetcher :func:`start` began for ``capture`` (a :class:`~roughtorch.io.capture.Capture`), if its
    plan is this capture's images in load order; None otherwise.  Each prefetcher is claimed once; the
    claimer closes it.

    Example:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.sim import example_capture
        >>> cap = load_capture(example_capture())
        >>> claim(cap) is None  # nothing started for it
        True
        >>> start(cap.path)
        True
        >>> pre = claim(cap)
        >>> pre.plan == capture_plan(cap)
        True
        >>> pre.close()
    """
    key = Path(capture.path).resolve()
    with _STARTED_LOCK:
        pre = _STARTED.pop(key, None)
    if pre is None:
        return None
    if pre.plan != capture_plan(capture):  # the manifest changed in between: start over
        pre.close()
        return None
    return pre


def discard() -> None:
    """Close every prefetcher that was started and not claimed (the command line calls it on exit).

    Example:
        >>> from roughtorch.sim import example_capture
        >>> start(example_capture().parent)
        True
        >>> discard(); len(_STARTED)
        0
    """
    with _STARTED_LOCK:
        pres = list(_STARTED.values())
        _STARTED.clear()
    for pre in pres:
        pre.close()
