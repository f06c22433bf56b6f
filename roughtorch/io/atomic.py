"""Atomic outputs: one file writer and one folder writer for everything roughtorch writes.

* :func:`atomic_file` / :func:`atomic_write`: a file is written under a unique temporary name in its
  destination folder (``.NAME.<random>.part``, from :func:`tempfile.mkstemp`, so concurrent writers of the same
  path never share a temporary file), flushed and ``fsync``-ed, given the mode a plain ``open()`` would give
  (``0o666 & ~umask``, typically ``0644``; ``mkstemp`` alone gives ``0600``), then renamed over the
  destination with :func:`os.replace`.  On any error the temporary file is removed and the destination is
  untouched: a reader sees the old file or the complete new one, never a partial one.
* :func:`atomic_directory`: a folder of outputs is built in a hidden sibling ``.NAME.tmp-<random>``
  (mode ``0o777 & ~umask``, typically ``0755``) and renamed to ``NAME`` when complete.  Missing parent
  folders are created (like ``mkdir -p``).  While it is being written the temporary folder is locked
  (``fcntl.flock`` on the folder itself, released when the process ends, even when killed), so another
  run never removes a live run's folder.  Before a run starts, leftovers of killed runs into the same
  parent (``.NAME.tmp-*`` and ``.NAME.old-*`` folders older than :data:`STALE_AFTER_S` that are not
  locked) are removed; the others are listed in :attr:`AtomicDirectory.left` so the caller can report them.

Plain Python (``os``, ``tempfile``, ``fcntl``): importable without torch.  On platforms without ``fcntl``
there is no lock, and only age decides what is stale.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["atomic_file", "atomic_write", "atomic_directory", "AtomicDirectory", "umask_mode",
           "remove_stale_temporaries", "STALE_AFTER_S", "pwrite_all", "fsync_file"]

STALE_AFTER_S = 24 * 3600.0
"""A temporary output folder untouched for this long (seconds), and not locked, is a killed run's leftover."""


def umask_mode(base: int = 0o666) -> int:
    """``base & ~umask``: the mode ``open()`` (``base=0o666``) or ``mkdir`` (``base=0o777``) would give.

    Examples:
        >>> old = os.umask(0o022)
        >>> oct(umask_mode()), oct(umask_mode(0o777))
        ('0o644', '0o755')
        >>> _ = os.umask(old)
    """
    mask = os.umask(0)
    os.umask(mask)
    return base & ~mask


def pwrite_all(fd: int, data, offset: int) -> None:
    """Write all of ``data`` (a contiguous buffer, e.g. a numpy array) at byte ``offset`` of the open file ``fd``
    (``os.pwrite`` may write less than asked: the rest follows).

    Example:
        >>> fd, p = tempfile.mkstemp()
        >>> pwrite_all(fd, b"abc", 2); os.close(fd)
        >>> Path(p).read_bytes()
        b'\\x00\\x00abc'
    """
    view = memoryview(data).cast("B")
    while view.nbytes:
        n = os.pwrite(fd, view, offset)
        view, offset = view[n:], offset + n


def fsync_file(path: str | os.PathLike) -> None:
    """Flush the file ``path`` to disk (``fsync``; opened for writing, as some platforms require).

    Example:
        >>> fd, p = tempfile.mkstemp(); os.close(fd)
        >>> fsync_file(p)
    """
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: not every platform opens folders)."""
    try:
        fd = os.open(str(folder), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_file(path: str | os.PathLike, *, suffix: str = ".part") -> Iterator[Path]:
    """Yield a unique temporary path beside ``path``; on normal exit it becomes ``path`` atomically.

    For writers that want a file name (OpenEXR, ``numpy.savez``).  ``suffix`` keeps an extension a writer
    insists on (``numpy.savez`` appends ``.npz`` unless the name ends with it).  The parent folder must
    exist.  On an exception the temporary file is removed and ``path`` is left as it was.

    Examples:
        >>> folder = Path(tempfile.mkdtemp())
        >>> with atomic_file(folder / "a.txt") as tmp:
        ...     _ = tmp.write_text("done")
        ...     tmp.name.startswith(".a.txt."), (folder / "a.txt").exists()
        (True, False)
        >>> (folder / "a.txt").read_text(), sorted(p.name for p in folder.iterdir())
        ('done', ['a.txt'])
    """
    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    fd, name = tempfile.mkstemp(prefix=f".{p.name}.", suffix=suffix, dir=str(folder))
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        fsync_file(tmp)  # the writer may have replaced the file: sync what is there now
        os.chmod(tmp, umask_mode(0o666))
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(folder)


def atomic_write(path: str | os.PathLike, data: bytes | str, *, encoding: str = "utf-8") -> Path:
    """Write ``data`` (bytes, or text encoded with ``encoding``, newlines unchanged) to ``path`` atomically.

    Returns ``path`` as a :class:`~pathlib.Path`.

    Examples:
        >>> p = atomic_write(Path(tempfile.mkdtemp()) / "report.json", '{"ok": true}')
        >>> p.name, p.read_bytes()
        ('report.json', b'{"ok": true}')
    """
    if isinstance(data, str):
        payload = data.encode(encoding)
    elif isinstance(data, (bytes, bytearray, memoryview)):
        payload = bytes(data)
    else:
        raise TypeError(f"atomic_write {path}: expected bytes or str, got {type(data).__name__}")
    p = Path(path)
    with atomic_file(p) as tmp, open(tmp, "wb") as fh:
        fh.write(payload)
    return p


# --------------------------------------------------------------------------------------------- folders
def _open_folder(folder: Path) -> int | None:
    """A read-only descriptor of ``folder`` to lock, or None where folders cannot be opened or locked."""
    if fcntl is None:
        return None
    try:
        return os.open(str(folder), os.O_RDONLY)
    except OSError:
        return None


def _lock(fd: int | None, blocking: bool) -> bool:
    """flock ``fd`` exclusively; False when another process holds it (non-blocking).  True without a lock."""
    if fd is None or fcntl is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
    except OSError:
        return False
    return True


def _close(fd: int | None) -> None:
    if fd is not None:
        os.close(fd)


def _prefixes(name: str) -> tuple[str, str]:
    return f".{name}.tmp-", f".{name}.old-"


def remove_stale_temporaries(out: str | os.PathLike, *, older_than_s: float = STALE_AFTER_S,
                             now: float | None = None) -> tuple[list[Path], list[tuple[Path, str]]]:
    """Remove killed runs' temporary folders for ``out`` (``.NAME.tmp-*``, ``.NAME.old-*`` beside it).

    A folder is removed when its modification time is older than ``older_than_s`` seconds and no process
    holds its lock.  Returns ``(removed, left)``; ``left`` pairs each folder kept with why it was kept.

    Examples:
        >>> parent = Path(tempfile.mkdtemp())
        >>> (parent / ".maps.tmp-abc").mkdir()
        >>> removed, left = remove_stale_temporaries(parent / "maps")  # just made: kept
        >>> removed, [why for _, why in left]
        ([], ['younger than 24 h: may belong to a running process'])
        >>> removed, left = remove_stale_temporaries(parent / "maps", now=time.time() + 2 * STALE_AFTER_S)
        >>> [p.name for p in removed], left
        (['.maps.tmp-abc'], [])
    """
    p = Path(out)
    parent = p.parent if str(p.parent) else Path(".")
    now = time.time() if now is None else now
    removed: list[Path] = []
    left: list[tuple[Path, str]] = []
    if not parent.is_dir():
        return removed, left
    prefixes = _prefixes(p.name)
    for entry in sorted(parent.iterdir()):
        if not entry.name.startswith(prefixes) or entry.is_symlink() or not entry.is_dir():
            continue
        try:
            age = now - entry.stat().st_mtime
        except OSError:
            continue
        fd = _open_folder(entry)
        try:
            if not _lock(fd, blocking=False):
                left.append((entry, "in use by a running process (locked)"))
                continue
            if age < older_than_s:
                left.append((entry, f"younger than {older_than_s / 3600:g} h: may belong to a running process"))
                continue
            shutil.rmtree(entry, ignore_errors=True)
            if entry.exists():
                left.append((entry, "could not be removed"))
            else:
                removed.append(entry)
        finally:
            _close(fd)
    return removed, left


@dataclass
class AtomicDirectory:
    """The folder being written (:attr:`tmp`), its destination and the leftovers of earlier runs.

    Examples:
        >>> AtomicDirectory(Path("out"), Path(".out.tmp-1"), left=[(Path(".out.tmp-0"), "locked")]).report()
        {'removed': [], 'left': [{'path': '.out.tmp-0', 'why': 'locked'}]}
    """

    out: Path
    tmp: Path
    removed: list[Path] = field(default_factory=list)
    left: list[tuple[Path, str]] = field(default_factory=list)

    def report(self) -> dict:
        """The ``temporary_folders`` report section: leftovers removed and kept (with why)."""
        return {"removed": [str(p) for p in self.removed],
                "left": [{"path": str(p), "why": why} for p, why in self.left]}


@contextmanager
def atomic_directory(out: str | os.PathLike, *, overwrite: bool = False,
                     older_than_s: float = STALE_AFTER_S) -> Iterator[AtomicDirectory]:
    """Build a folder of outputs in a locked temporary sibling and rename it to ``out`` on normal exit.

    Creates the parents of ``out`` (``mkdir -p``) and removes stale leftovers first
    (:func:`remove_stale_temporaries`).  An existing ``out`` is replaced only when it is empty or
    ``overwrite`` is True (callers validate that beforehand, e.g. :func:`roughtorch.io.outputs.check_output_dir`);
    otherwise :class:`FileExistsError`.  On an exception the temporary folder is removed and ``out`` is
    left as it was.

    Examples:
        >>> out = Path(tempfile.mkdtemp()) / "run" / "maps"
        >>> with atomic_directory(out) as d:
        ...     _ = (d.tmp / "normal.exr").write_bytes(b"x")
        ...     d.tmp.name.startswith(".maps.tmp-"), out.exists()
        (True, False)
        >>> sorted(p.name for p in out.iterdir()), sorted(p.name for p in out.parent.iterdir())
        (['normal.exr'], ['maps'])
    """
    out = Path(out)
    parent = out.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    removed, left = remove_stale_temporaries(out, older_than_s=older_than_s)
    tmp = Path(tempfile.mkdtemp(prefix=_prefixes(out.name)[0], dir=str(parent)))
    fd = _open_folder(tmp)
    try:
        _lock(fd, blocking=True)  # a new folder: nobody else holds it
        os.chmod(tmp, umask_mode(0o777))
        state = AtomicDirectory(out=out, tmp=tmp, removed=removed, left=left)
        try:
            yield state
            old = None
            if out.exists():
                if out.is_dir() and any(out.iterdir()):
                    if not overwrite:
                        raise FileExistsError(f"{out}: output folder already holds files")
                    old = Path(tempfile.mkdtemp(prefix=_prefixes(out.name)[1], dir=str(parent)))
                    os.rename(out, old / "out")
                else:
                    out.rmdir()
            os.rename(tmp, out)
            _fsync_dir(parent)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    finally:
        _close(fd)
