"""roughtorch.io.atomic: the one atomic file writer and the atomic output folder (umask, unique temporary
names under concurrent writers, nothing partial on failure, stale temporary folders of killed runs)."""
from __future__ import annotations

import multiprocessing as mp
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from roughtorch.io.atomic import (
    STALE_AFTER_S,
    atomic_directory,
    atomic_file,
    atomic_write,
    remove_stale_temporaries,
    umask_mode,
)


@pytest.fixture
def umask():
    """Set a umask for the test and restore the old one."""
    old = os.umask(0o022)

    def set_mask(m: int) -> None:
        os.umask(m)

    yield set_mask
    os.umask(old)


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_file_mode_follows_umask(tmp_path, umask, mask):
    umask(mask)
    p = atomic_write(tmp_path / "a.txt", "hello\n")
    assert p.read_text() == "hello\n"
    assert _mode(p) == 0o666 & ~mask  # what open() gives, not mkstemp's 0600
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert _mode(p) == _mode(plain)
    assert umask_mode(0o777) == 0o777 & ~mask


def test_atomic_file_path_writer_and_overwrite(tmp_path, umask):
    dst = tmp_path / "t.npz"
    for k in range(2):  # a writer that wants a file name (numpy appends .npz unless the name ends with it)
        with atomic_file(dst, suffix=".npz") as tmp:
            assert tmp.parent == tmp_path and tmp.name.startswith(".t.npz.") and tmp != dst
            np.savez_compressed(tmp, x=np.arange(3) + k)
        assert np.array_equal(np.load(dst)["x"], np.arange(3) + k)
    assert _mode(dst) == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz"]


def test_failure_leaves_old_file_and_no_temporary(tmp_path):
    dst = tmp_path / "keep.txt"
    atomic_write(dst, "old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_file(dst) as tmp:
            tmp.write_text("half of the new cont")
            raise RuntimeError("boom")
    assert dst.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]
    with pytest.raises(TypeError):
        atomic_write(tmp_path / "new.txt", 12345)  # not bytes/str: fails before anything exists
    assert not (tmp_path / "new.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def _writer(args):
    path, k, n = args
    for i in range(n):
        atomic_write(path, (f"{k}:{i}\n" * 2000).encode())
    return k


def test_concurrent_writers_never_collide(tmp_path):
    """Several processes rewrite one path: every temporary name is unique (a fixed name such as
    ``NAME.tmp.npz`` would let one writer rename another's half-written file), so the file is always
    one writer's complete payload."""
    dst = tmp_path / "shared.txt"
    ctx = mp.get_context("fork") if sys.platform != "win32" else mp.get_context()
    with ctx.Pool(4) as pool:
        res = pool.map_async(_writer, [(dst, k, 40) for k in range(4)])
        seen = set()
        while not res.ready():
            if dst.exists():
                text = dst.read_text()
                lines = text.splitlines()
                assert len(lines) == 2000 and len(set(lines)) == 1  # never partial, never mixed
                seen.add(lines[0])
        assert sorted(res.get()) == [0, 1, 2, 3]
    lines = dst.read_text().splitlines()
    assert len(lines) == 2000 and len(set(lines)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared.txt"]


def test_mkstemp_names_are_unique(tmp_path):
    names = set()
    for _ in range(50):
        with atomic_file(tmp_path / "x.bin") as tmp:
            names.add(tmp.name)
            tmp.write_bytes(b"1")
    assert len(names) == 50


# ---------------------------------------------------------------------------------------------- folders
def test_atomic_directory_creates_parents_and_modes(tmp_path, umask):
    out = tmp_path / "results" / "deep" / "run1"
    with atomic_directory(out) as state:
        assert state.tmp.parent == out.parent and state.tmp.name.startswith(".run1.tmp-")
        assert not out.exists()
        (state.tmp / "sub").mkdir()
        atomic_write(state.tmp / "sub" / "f.txt", "x")
    assert (out / "sub" / "f.txt").read_text() == "x"
    assert _mode(out) == 0o755 and _mode(out / "sub") == 0o755 and _mode(out / "sub" / "f.txt") == 0o644
    assert sorted(p.name for p in out.parent.iterdir()) == ["run1"]


def test_atomic_directory_failure_leaves_nothing(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(ValueError):
        with atomic_directory(out) as state:
            (state.tmp / "half.exr").write_bytes(b"12")
            raise ValueError("bad input")
    assert list(tmp_path.iterdir()) == []


def test_atomic_directory_replace(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(FileExistsError):
        with atomic_directory(out) as state:
            (state.tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["old.txt"]
    with atomic_directory(out, overwrite=True) as state:
        (state.tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def _age(p: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(p, (t, t))


def test_stale_temporaries_removed_young_and_locked_kept(tmp_path):
    stale = tmp_path / ".run.tmp-dead1"
    stale.mkdir()
    (stale / "diffuse_albedo.exr").write_bytes(b"partial")
    _age(stale, STALE_AFTER_S + 60)
    old = tmp_path / ".run.old-dead2"
    (old / "out").mkdir(parents=True)
    _age(old, 3 * STALE_AFTER_S)
    young = tmp_path / ".run.tmp-young"
    young.mkdir()
    other = tmp_path / ".other.tmp-dead3"  # another output's leftovers: not ours to judge
    other.mkdir()
    _age(other, 2 * STALE_AFTER_S)
    # a live run in another process: it holds the lock of its (old-looking) temporary folder
    live = tmp_path / ".run.tmp-live"
    live.mkdir()
    _age(live, 2 * STALE_AFTER_S)
    code = ("import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDONLY); fcntl.flock(fd, fcntl.LOCK_EX); "
            "print('locked', flush=True); time.sleep(30)")
    holder = subprocess.Popen([sys.executable, "-c", code, str(live)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with atomic_directory(tmp_path / "run") as state:
            (state.tmp / "report.json").write_text("{}")
        assert [p.name for p in state.removed] == [".run.old-dead2", ".run.tmp-dead1"]
        left = {p.name: why for p, why in state.left}
        assert set(left) == {".run.tmp-live", ".run.tmp-young"}
        assert "locked" in left[".run.tmp-live"] and "younger" in left[".run.tmp-young"]
        rep = state.report()
        assert {d["path"] for d in rep["left"]} == {str(live), str(young)}
        assert live.exists() and young.exists() and other.exists()
        assert not stale.exists() and not old.exists()
    finally:
        holder.kill()
        holder.wait()
    removed, left = remove_stale_temporaries(tmp_path / "run")  # the lock died with its process
    assert removed == [live] and [p for p, _ in left] == [young]


def test_live_run_folder_is_locked_while_written(tmp_path):
    """While a run writes, another run's cleanup must not remove its folder, however old it looks."""
    with atomic_directory(tmp_path / "run") as state:
        _age(state.tmp, 10 * STALE_AFTER_S)
        code = ("import sys; from roughtorch.io.atomic import remove_stale_temporaries as r; "
                "removed, left = r(sys.argv[1]); print(len(removed), [w for _, w in left])")
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
        out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "run")], capture_output=True, text=True,
                             env=env, check=True).stdout
        assert out.startswith("0 ") and "locked" in out
        assert state.tmp.exists()
        (state.tmp / "done.txt").write_text("1")
    assert (tmp_path / "run" / "done.txt").exists()


def test_atomic_module_does_not_import_torch():
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    # the module itself needs no torch: load it standalone from its file
    code = ("import importlib.util, sys; spec = importlib.util.spec_from_file_location('a', sys.argv[1]); "
            "m = importlib.util.module_from_spec(spec); sys.modules['a'] = m; spec.loader.exec_module(m); "
            "print('torch' in sys.modules)")
    path = Path(__file__).resolve().parents[2] / "roughtorch" / "io" / "atomic.py"
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, env=env,
                         check=True).stdout
    assert out.strip() == "False"
