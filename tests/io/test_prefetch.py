"""The background image prefetcher (roughtorch.io.prefetch) and its use by the loader and the command line."""
from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from roughtorch.errors import ImageReadError
from roughtorch.io import prefetch
from roughtorch.io.capture import load_capture
from roughtorch.io.common import Image
from roughtorch.io.exr import read_exr, write_exr
from roughtorch.io.prefetch import ImagePrefetcher, capture_plan
from roughtorch.io.responses import load_responses
from roughtorch.sim import example_capture


def _prefetch_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "roughtorch-prefetch" and t.is_alive()]


@pytest.fixture
def plan(tmp_path):
    for i in range(4):
        write_exr(tmp_path / f"{i}.exr", np.full((1, 2, 3), float(i), np.float32), ("Y",))
    return [(tmp_path / f"{i}.exr", f"images[{i}].file") for i in range(4)]


def test_same_images_in_order_and_out_of_plan_requests_decoded_on_the_spot(plan, tmp_path):
    with ImagePrefetcher(plan) as pre:
        assert float(pre.get(*plan[0]).data[0, 0, 0]) == 0.0
        # a request that is not the plan's next (a dark frame, a mask) is decoded on the spot ...
        assert float(pre.get(*plan[3]).data[0, 0, 0]) == 3.0
        # ... and does not advance the plan
        assert [float(pre.get(*p).data[0, 0, 0]) for p in plan[1:]] == [1.0, 2.0, 3.0]
        assert not pre.running
    assert not _prefetch_threads()


def test_a_decode_error_is_raised_for_its_image_in_the_callers_thread(plan):
    plan[1][0].write_bytes(b"\x76\x2f\x31\x01" + b"\0" * 40)  # EXR magic, then garbage
    with ImagePrefetcher(plan) as pre:
        assert float(pre.get(*plan[0]).data[0, 0, 0]) == 0.0
        with pytest.raises(ImageReadError, match=r"1\.exr: images\[1\]\.file: corrupt or truncated OpenEXR"):
            pre.get(*plan[1])
        assert float(pre.get(*plan[2]).data[0, 0, 0]) == 2.0  # the others are unaffected
    assert not _prefetch_threads()


def test_budget_bounds_the_images_held_ahead(plan):
    decoded = []

    def read(path, field=None):
        decoded.append(path)
        return read_exr(path, field=field)

    one = read_exr(plan[0][0]).data.nbytes
    pre = ImagePrefetcher(plan, budget_bytes=2 * one, read=read)  # room for two images ahead
    time.sleep(0.3)
    assert len(decoded) == 2  # it decoded two, then waits: a third would not fit the budget
    pre.get(*plan[0])
    time.sleep(0.3)
    assert len(decoded) == 3
    pre.close()
    assert not _prefetch_threads()


def test_close_drops_what_is_held_and_stops_the_thread(plan):
    pre = ImagePrefetcher(plan)
    pre.close()
    assert not pre.running and not _prefetch_threads()
    assert isinstance(pre.get(*plan[0]), Image)  # a closed prefetcher still answers, decoding on the spot


def test_load_responses_is_identical_with_and_without_prefetch():
    cap = load_capture(example_capture())
    a = load_responses(cap, prefetch=True)
    b = load_responses(cap, prefetch=False)
    np.testing.assert_array_equal(a.specular, b.specular)
    np.testing.assert_array_equal(a.diffuse, b.diffuse)
    assert a.counts == b.counts and a.warnings == b.warnings
    assert not _prefetch_threads()


def test_a_started_prefetch_is_claimed_by_the_loader_of_that_capture_only():
    path = example_capture()
    other = load_capture(example_capture())
    assert prefetch.start(path.parent)
    assert prefetch.claim(other) is None  # another capture does not take it
    cap = load_capture(path)
    pre = prefetch.claim(cap)
    assert pre is not None and pre.plan == capture_plan(cap)
    pre.close()
    assert prefetch.claim(cap) is None  # claimed once


def test_cli_fit_prefetches_the_capture_not_the_output_folder(tmp_path, monkeypatch):
    from roughtorch import cli

    started = []
    monkeypatch.setattr(prefetch, "start", lambda p, **k: started.append(Path(p)) or False)
    cap = example_capture(tmp_path / "cap")
    out = tmp_path / "maps"
    out.mkdir()
    (out / "capture.json").write_text("{}")  # an output folder that looks like a capture
    assert cli._prefetch_early(["fit", "--out", str(out), str(cap.parent), "--quiet"]) is False
    assert started == [cap.parent]
    assert not cli._prefetch_early(["info", str(cap.parent)])  # other commands: no prefetch
    assert not cli._prefetch_early(["fit", "--help"])


def test_cli_fit_with_prefetch_writes_the_same_maps_and_leaves_no_thread(tmp_path):
    from roughtorch import cli

    cap = example_capture(tmp_path / "cap")
    assert cli.main(["fit", str(cap.parent), "--out", str(tmp_path / "a"), "--quiet", "--no-previews"]) == 0
    assert not _prefetch_threads()
    from roughtorch.pipeline import fit

    fit(cap.parent, tmp_path / "b", quiet=True, previews=False)
    written = sorted((tmp_path / "a").glob("*.exr"))
    assert len(written) == 8
    for f in written:  # the same bytes: same values, same encoder
        assert f.read_bytes() == (tmp_path / "b" / f.name).read_bytes(), f.name
    # bad arguments after an early start: exit 2, and the unclaimed prefetch is stopped
    with pytest.raises(SystemExit) as e:
        cli.main(["fit", str(cap.parent), "--out", str(tmp_path / "c"), "--tile", "x"])
    assert e.value.code == 2
    assert not _prefetch_threads()
