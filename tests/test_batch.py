"""``roughtorch batch`` / :func:`roughtorch.batch.fit_many` on Dask LocalClusters of 2 worker processes.

Six small captures (32 x 32 and 24 x 24; pair, series and unpolarized; SH_9 and the paper's 7 isotropic
patterns; two sharing the folder name ``view1``), one broken (an image that is not an EXR):

* the batch writes 5 outputs whose files (EXR maps and PNG previews) are byte-identical to single
  ``roughtorch fit`` runs with the same options, and whose EXR arrays decode equal (exactly: the same code
  on the same inputs), plus 1 error row; the CLI exits 3;
* a rerun skips all 5 (files untouched), ``--force`` refits them, a touched image refits that capture only;
* a worker process SIGKILLed while its task runs: the task is re-run elsewhere and every good capture is fitted;
* a fit killed while writing leaves no folder that looks finished (only a hidden temporary folder, which the
  next batch removes), and an output being replaced stays the old, complete one.

Cluster start-up is the main cost: one cluster made by the CLI, one shared by the other tests.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from roughtorch.batch import FIT_OPTIONS, capture_names, fit_many, input_hash
from roughtorch.cli import main
from roughtorch.errors import RoughtorchError
from roughtorch.io import read_exr
from roughtorch.patterns import PAPER_ISOTROPIC_7, SH_9

from .capture_factory import write_capture

ROOT = Path(__file__).resolve().parents[1]
GOOD = {  # output name -> (folder, write_capture arguments)
    "a__view1": ("a/view1", {"patterns": SH_9, "size": 32}),
    "b__view1": ("b/view1", {"patterns": SH_9, "size": 32, "anisotropic": False}),
    "iso7": ("iso7", {"patterns": PAPER_ISOTROPIC_7, "size": 24, "anisotropic": False}),
    "series": ("series", {"patterns": SH_9, "size": 24, "polarization": "series"}),
    "unpolarized": ("unpolarized", {"patterns": SH_9, "size": 24, "polarization": "none"}),
}
FIT_ARGS = ["--tile", "16"]  # the same options for the single fits and the batch (several tiles per capture)


def _files(d: Path) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def caps(tmp_path_factory):
    """The six captures and the single-fit references (``roughtorch fit``, in this process)."""
    root = tmp_path_factory.mktemp("batch")
    paths = {}
    (root / "ref").mkdir()
    for name, (folder, kw) in GOOD.items():
        kw = dict(kw)
        write_capture(root / "caps" / folder, kw.pop("patterns"), **kw)
        paths[name] = root / "caps" / folder
        assert main(["fit", str(paths[name]), "--out", str(root / "ref" / name), "--quiet", *FIT_ARGS]) == 0
    write_capture(root / "caps" / "broken", SH_9, size=24)
    m = json.loads((root / "caps" / "broken" / "capture.json").read_text())
    (root / "caps" / "broken" / m["images"][5]["file"]).write_bytes(b"not an exr")
    paths["broken"] = root / "caps" / "broken"
    return {"root": root, "paths": paths, "ref": root / "ref"}


@pytest.fixture(scope="module")
def cluster():
    """A shared LocalCluster (2 single-threaded worker processes with nannies) and a client on it."""
    from distributed import Client

    from roughtorch.batch import local_cluster

    c = local_cluster(2, allowed_failures=2)
    client = Client(c)
    yield c, client
    client.close()
    c.close()


@pytest.fixture(scope="module")
def first_run(caps):
    """``roughtorch batch`` over the six captures with its own local cluster of 2 workers."""
    out = caps["root"] / "out"
    import io
    from contextlib import redirect_stderr, redirect_stdout

    o, e = io.StringIO(), io.StringIO()
    with redirect_stdout(o), redirect_stderr(e):
        rc = main(["batch", *(str(p) for p in caps["paths"].values()), "--out", str(out), "--workers", "2",
                   *FIT_ARGS])
    return {"rc": rc, "out": out, "stdout": o.getvalue(), "stderr": e.getvalue(),
            "table": json.loads((out / "batch.json").read_text())}


def _assert_identical(out: Path, ref: Path) -> None:
    got, want = _files(out), _files(ref)
    assert sorted(got) == sorted(want)
    for rel in want:
        if rel != "report.json":  # the report holds timings and the batch section
            assert got[rel] == want[rel], rel
    ra, rb = (json.loads((d / "report.json").read_text()) for d in (ref, out))
    maps = rb["batch"]["maps"]  # the spec's maps (and the model's, with --model)
    assert sorted(p.stem for p in ref.glob("*.exr")) == sorted(maps) and {"roughness", "mask"} <= set(maps)
    for stem, names in maps.items():  # the decoded arrays too, exactly
        a, b = (read_exr(d / f"{stem}.exr", channels=tuple(names)) for d in (ref, out))
        assert a.channels == b.channels == tuple(names)
        np.testing.assert_array_equal(a.data, b.data)
    for k in ("method", "outputs", "valid_pixels", "statistics", "masked_pixels_by_reason", "warnings"):
        assert ra[k] == rb[k], k
    if "mapping" in ra:
        assert ra["mapping"]["table"] == rb["mapping"]["table"] and "brdf_" + rb["batch"]["options"]["model"] in maps


def test_batch_matches_single_fits_and_isolates_the_broken_capture(caps, first_run):
    assert first_run["rc"] == 3
    rows = {r["name"]: r for r in first_run["table"]["captures"]}
    assert list(rows) == [*GOOD, "broken"]  # in the order given; the two view1 folders named by their parents
    assert first_run["table"]["summary"] == {"ok": 5, "skipped": 0, "failed": 1, "pending": 0}
    for name in GOOD:
        r = rows[name]
        assert r["status"] == "ok" and r["error"] is None and r["worker"].startswith("tcp://")
        assert r["method"] == json.loads((caps["ref"] / name / "report.json").read_text())["method"]["name"]
        assert 0.99 < r["valid_fraction"] <= 1.0 and {"load_s", "fit_s", "write_s", "task_s"} <= set(r["timings"])
        _assert_identical(first_run["out"] / name, caps["ref"] / name)
        rep = json.loads((first_run["out"] / name / "report.json").read_text())
        opts = {**FIT_OPTIONS, "tile": 16}
        assert rep["batch"]["input_hash"] == input_hash(caps["paths"][name], opts)
    assert rows["iso7"]["method"] == "isotropic" and rows["a__view1"]["method"] == "full"
    bad = rows["broken"]
    assert bad["status"] == "failed" and bad["method"] is None and bad["valid_fraction"] is None
    assert "images[5].file" in bad["error"] and "broken" in bad["error"] and "\n" not in bad["error"]
    assert not (first_run["out"] / "broken").exists()
    err = first_run["stderr"].strip().splitlines()
    assert len(err) == 1 and "broken: failed:" in err[0] and "images[5].file" in err[0]
    assert "dashboard:" in first_run["stdout"] and "5 fitted, 0 already complete, 1 failed" in first_run["stdout"]
    assert sorted(p.name for p in first_run["out"].iterdir()) == sorted([*GOOD, "batch.json"])  # no leftovers


def test_rerun_skips_complete_outputs_force_refits_touch_refits_one(caps, first_run, cluster, capsys):
    _, client = cluster
    out = first_run["out"]
    before = {n: {p.name: p.stat().st_mtime_ns for p in (out / n).glob("*")} for n in GOOD}
    args = ["batch", *(str(p) for p in caps["paths"].values()), "--out", str(out), "--scheduler",
            client.scheduler.address, *FIT_ARGS]
    assert main(args) == 3  # the broken capture fails again
    table = json.loads((out / "batch.json").read_text())
    assert table["summary"] == {"ok": 0, "skipped": 5, "failed": 1, "pending": 0}
    for r in table["captures"][:5]:
        assert r["status"] == "skipped" and r["method"] in ("full", "isotropic") and r["valid_fraction"] > 0.99
    assert {n: {p.name: p.stat().st_mtime_ns for p in (out / n).glob("*")} for n in GOOD} == before
    capsys.readouterr()

    rows = fit_many(list(caps["paths"].values()), out, client, force=True, tile=16)
    assert [r["status"] for r in rows] == ["ok"] * 5 + ["failed"]
    for name in GOOD:
        _assert_identical(out / name, caps["ref"] / name)
        assert (out / name / "report.json").stat().st_mtime_ns != before[name]["report.json"]

    img = min((caps["paths"]["iso7"] / "img").iterdir())  # same bytes, new mtime: inputs may have changed
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    rows = fit_many(list(caps["paths"].values())[:5], out, client, tile=16)
    assert {r["name"]: r["status"] for r in rows} == {**{n: "skipped" for n in GOOD}, "iso7": "ok"}
    rows = fit_many(list(caps["paths"].values())[:5], out, client, tile=16, previews=False)  # other options
    assert {r["status"] for r in rows} == {"ok"} and not (out / "iso7" / "previews").exists()


def test_model_postprocess_as_fit_model(cluster, tmp_path):
    """``--model ward``: the batch task runs fit's model postprocess; the outputs equal ``fit --model ward``'s."""
    _, client = cluster
    write_capture(tmp_path / "cap", SH_9, size=12)
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "ref"), "--quiet", "--model", "ward"]) == 0
    rows = fit_many([tmp_path / "cap"], tmp_path / "out", client, model="ward")
    assert rows[0]["status"] == "ok", rows
    _assert_identical(tmp_path / "out" / "cap", tmp_path / "ref")
    assert fit_many([tmp_path / "cap"], tmp_path / "out", client, model="ward")[0]["status"] == "skipped"


def _stall_first_attempt(res) -> None:
    """postprocess hook: on the first attempt at a capture holding a ``stall`` file, record this worker's pid and
    wait (the test kills this process); later attempts go on."""
    root = Path(res.capture.root)
    pid = root / "stall.pid"
    if (root / "stall").exists() and not pid.exists():
        tmp = root / f"stall.pid.{os.getpid()}"
        tmp.write_text(str(os.getpid()))
        os.replace(tmp, pid)
        time.sleep(120)


def test_worker_killed_mid_task_batch_completes(caps, cluster):
    _c, client = cluster
    root = caps["root"] / "fault"
    names = ("a__view1", "iso7", "unpolarized")
    paths = [caps["paths"][n] for n in names]
    slow = root / "slow"
    write_capture(slow, SH_9, size=24)
    (slow / "stall").touch()
    killed = {}

    def killer():
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not (slow / "stall.pid").exists():
            time.sleep(0.05)
        killed["pid"] = int((slow / "stall.pid").read_text())
        os.kill(killed["pid"], signal.SIGKILL)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    rows = fit_many([*paths, slow], root / "out", client, postprocess=_stall_first_attempt)
    t.join(5)
    assert killed["pid"] not in {p for p in client.run(os.getpid).values()}  # that process is gone
    assert [r["status"] for r in rows] == ["ok"] * 4, rows
    for ref, r in zip(names, rows):  # the maps equal the single fits' (the model maps are extra there)
        for stem in ("roughness", "specular_normal", "specular_albedo", "mask"):
            assert (root / "out" / r["name"] / f"{stem}.exr").read_bytes() == \
                (caps["ref"] / ref / f"{stem}.exr").read_bytes()
    rep = json.loads((root / "out" / "slow" / "report.json").read_text())
    assert rep["batch"]["options"]["postprocess"].endswith("_stall_first_attempt")
    assert sorted(p.name for p in (root / "out").iterdir()) == sorted([r["name"] for r in rows] + ["batch.json"])


def _fail_or_die(res) -> None:
    """postprocess hook: counts its attempts in the capture folder; ``raise`` there: an unexpected exception,
    ``die`` there: the worker process dies (SIGKILL of itself)."""
    root = Path(res.capture.root)
    if (root / "raise").exists() or (root / "die").exists():
        with open(root / "attempts", "a") as f:
            f.write(f"{os.getpid()}\n")
    if (root / "raise").exists():
        raise RuntimeError("unexpected trouble")
    if (root / "die").exists():
        os.kill(os.getpid(), signal.SIGKILL)


def test_unexpected_error_retried_then_row_and_worker_deaths_give_up(caps, cluster, tmp_path):
    """An unexpected exception is re-run ``retries`` times, then fails its row alone; a capture that kills its
    worker every time is given up after the allowed failures (KilledWorker), with no output; the good one is fitted."""
    _, client = cluster
    for name, flag in (("raises", "raise"), ("dies", "die")):
        write_capture(tmp_path / name, SH_9, size=12)
        (tmp_path / name / flag).touch()
    rows = fit_many([tmp_path / "raises", caps["paths"]["iso7"], tmp_path / "dies"], tmp_path / "out", client,
                    retries=1, postprocess=_fail_or_die)
    by = {r["name"]: r for r in rows}
    assert by["iso7"]["status"] == "ok"
    assert by["raises"]["status"] == "failed" and by["raises"]["error"] == "internal error: RuntimeError: unexpected trouble"
    assert len((tmp_path / "raises" / "attempts").read_text().split()) == 2  # the first run and 1 retry
    assert by["dies"]["status"] == "failed" and "worker died while fitting, 3 time(s)" in by["dies"]["error"]
    assert len((tmp_path / "dies" / "attempts").read_text().split()) == 3  # allowed-failures 2 (the cluster's) + 1
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["batch.json", "iso7"]
    table = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert table["summary"] == {"ok": 1, "skipped": 0, "failed": 2, "pending": 0} and table["finished"]


_KILL_WHILE_WRITING = """
import sys, time, pathlib
import roughtorch.io.outputs as outputs
from roughtorch.batch import FIT_OPTIONS, fit_one
signal_file = pathlib.Path(sys.argv[3])
def stall(*a, **k):  # the previews come after the EXR maps and before report.json
    signal_file.write_text("writing")
    time.sleep(120)
outputs.write_png = stall
fit_one(sys.argv[1], "x", sys.argv[2], dict(FIT_OPTIONS), force=True)
"""


def test_fit_killed_while_writing_leaves_nothing_finished_looking(caps, cluster, tmp_path):
    _, client = cluster
    cap = caps["paths"]["series"]
    out = tmp_path / "out"
    assert fit_many([cap], out, client)[0]["status"] == "ok"  # a complete output, to be replaced by a forced refit
    old = _files(out / "series")
    new_dst = out / "fresh"
    procs = []
    for dst, sig in ((out / "series", tmp_path / "sig1"), (new_dst, tmp_path / "sig2")):
        procs.append((subprocess.Popen([sys.executable, "-c", _KILL_WHILE_WRITING, str(cap), str(dst), str(sig)],
                                       cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}), sig))
    for p, sig in procs:
        deadline = time.monotonic() + 90
        while not sig.exists() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sig.exists(), "the fit did not reach its writing stage"
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    assert not new_dst.exists()  # a fresh output killed mid-write: nothing under its name
    assert _files(out / "series") == old  # an output being replaced: still the old, complete one
    tmps = sorted(p.name for p in out.iterdir() if p.name.startswith("."))
    assert len(tmps) == 2 and all(".tmp-" in n for n in tmps)  # hidden, without report.json
    assert not any((out / n / "report.json").exists() for n in tmps)
    assert any((out / n / "roughness.exr").exists() for n in tmps)  # it was killed mid-way indeed
    rows = fit_many([cap], out, client)  # resumes: the old output is complete for these options
    assert rows[0]["status"] == "skipped"
    assert not (out / ".series.tmp-").exists() and not [n for n in os.listdir(out) if n.startswith(".series.")]


def test_capture_names_unique_and_order_independent(tmp_path):
    dirs = [tmp_path / "x" / "obj1" / "view1", tmp_path / "x" / "obj2" / "view1", tmp_path / "y" / "obj1" / "view1",
            tmp_path / "solo", tmp_path / "batch.json"]
    names = capture_names([*dirs, dirs[0] / "capture.json"])  # a capture given twice (folder, file) is fitted once
    assert [n for n, _ in names] == ["x__obj1__view1", "obj2__view1", "y__obj1__view1", "solo", "batch.json-2"]
    assert [d for _, d in names] == [d.resolve() for d in dirs]
    assert dict(capture_names(reversed(dirs))) == dict(names)
    two = dict(capture_names([tmp_path / "c" / "a_b", tmp_path / "a b"]))
    assert set(two) == {f"{tmp_path.name}__a_b", "c__a_b"}
    same = capture_names([tmp_path / "a_b", tmp_path / "a b"])  # equal once sanitised: numbered by sorted path
    assert same == [("a_b-2", (tmp_path / "a_b").resolve()), ("a_b", (tmp_path / "a b").resolve())]


def test_input_hash_tracks_manifest_files_and_options(tmp_path):
    write_capture(tmp_path / "cap", SH_9, size=8)
    h = input_hash(tmp_path / "cap", FIT_OPTIONS)
    assert h == input_hash(tmp_path / "cap" / "capture.json", dict(FIT_OPTIONS)) and len(h) == 64
    assert h != input_hash(tmp_path / "cap", {**FIT_OPTIONS, "tile": 128})
    mask = tmp_path / "cap" / "mask.png"
    st = mask.stat()
    os.utime(mask, ns=(st.st_atime_ns, st.st_mtime_ns + 1))
    h2 = input_hash(tmp_path / "cap", FIT_OPTIONS)
    assert h2 != h
    m = tmp_path / "cap" / "capture.json"
    m.write_text(m.read_text() + " ")
    assert input_hash(tmp_path / "cap", FIT_OPTIONS) != h2


def test_bad_arguments_exit_2_nothing_written(tmp_path, capsys):
    write_capture(tmp_path / "cap", SH_9, size=8)
    (tmp_path / "file").write_text("x")
    cases = [
        (["--out", str(tmp_path / "file")], "not a folder"),
        (["--out", str(tmp_path / "o"), "--workers", "0"], "--workers"),
        (["--out", str(tmp_path / "o"), "--refine"], "--refine"),
        (["--out", str(tmp_path / "o"), "--tile", "0"], "--tile"),
        (["--out", str(tmp_path / "o"), "--retries", "-1"], "--retries"),
        (["--out", str(tmp_path / "o"), "--device", "tpu"], "--device"),
        (["--out", str(tmp_path / "nope" / "o")], "parent folder"),
        (["--out", str(tmp_path / "o"), "--workers", "2", "--scheduler", "tcp://127.0.0.1:9"], "--workers"),
    ]
    for extra, needle in cases:
        assert main(["batch", str(tmp_path / "cap"), *extra]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0], (extra, err)
    assert not (tmp_path / "o").exists()
    with pytest.raises(RoughtorchError, match="--scheduler: cannot connect"):
        fit_many([tmp_path / "cap"], tmp_path / "o", scheduler="tcp://127.0.0.1:9", connect_timeout=1)
    with pytest.raises(RoughtorchError, match="unknown fit option"):
        fit_many([tmp_path / "cap"], tmp_path / "o", overwrite=True)
    assert not (tmp_path / "o").exists()


def test_missing_dask_one_line_exit_2(tmp_path, capsys, monkeypatch):
    write_capture(tmp_path / "cap", SH_9, size=8)
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    assert main(["batch", str(tmp_path / "cap"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'roughtorch[batch]'" in err[0]
    assert not (tmp_path / "o").exists()
