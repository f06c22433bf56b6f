"""Fit many captures as Dask tasks: ``roughtorch batch`` and :func:`fit_many`.

One task per capture, each running the same code as ``roughtorch fit`` (:func:`roughtorch.pipeline.fit`,
with the ``--model`` / ``--refine`` postprocess of :mod:`roughtorch.cli.fit`), writing ``DIR/<name>/``.
By default the tasks run on a :class:`dask.distributed.LocalCluster` of one single-threaded worker process
per core (torch gets ``cores // workers`` threads in each); ``scheduler="tcp://host:8786"`` (or a
``client``) runs them on an existing cluster (``dask-jobqueue`` on SLURM/PBS, Kubernetes, ...), which must
see the capture and output folders at the same paths.

Names: ``<name>`` is the capture folder's name.  Captures whose folder names clash are named by their
shortest distinguishing path suffix joined with ``__`` (``objA/view1`` and ``objB/view1`` ->
``objA__view1``, ``objB__view1``; characters other than letters, digits and ``._+-`` become ``_``); names
that still clash (made equal by that replacement, or ``batch.json``) are numbered ``-2``, ``-3``, ... in
sorted path order, so names depend on the set of captures only, not on the order given.  A capture given twice is fitted once.

Resumable, idempotent: each output's ``report.json`` carries ``batch.input_hash`` (:func:`input_hash`: a
SHA-256 of capture.json's content, the size and mtime of every file it references, the fit options and
the roughtorch version).  A capture whose ``DIR/<name>/report.json`` holds the same hash is skipped;
``force=True`` refits.  A changed input or option refits and replaces the old output.  Outputs are
written atomically by :func:`roughtorch.io.outputs.write_outputs` (a hidden ``.<name>.tmp-*`` folder renamed
when complete), so a task killed mid-way never leaves a folder that looks finished; hidden leftovers of
killed tasks are removed at the start and the end of a batch (so one output ``DIR`` serves one batch at a
time).

Failures: a bad capture (a :class:`~roughtorch.errors.RoughtorchError`) fails alone, with its one-line
error in its row, and is not retried.  An unexpected exception is retried ``retries`` times, on any
worker.  A worker that dies mid-task (killed, out of memory, pre-empted) is restarted by its nanny and
the scheduler re-runs its task elsewhere, up to ``distributed.scheduler.allowed-failures`` times (set
to ``retries`` on the local cluster made here), after which the row says so.  On the local cluster a
worker holds only the task it runs; on another cluster, set ``distributed.scheduler.worker-saturation: 1.0``
on the scheduler for the same isolation (Dask's default 1.1 queues a second task on a single-threaded
worker, and a worker's death counts against every task it holds).

The table (one row per capture, in the order given) is returned and written to ``DIR/batch.json``
after every finished capture (atomically): ``name``, ``path``, ``output``, ``status``
(``ok``/``skipped``/``failed``), ``method``, ``valid_fraction``, ``timings`` (the fit's stage times in
seconds plus ``task_s``), ``worker``, ``error``.

Dask is imported here only, lazily: ``pip install 'roughtorch[batch]'``.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .errors import RoughtorchError

__all__ = [
    "BATCH_FORMAT",
    "FIT_OPTIONS",
    "MODELS",
    "DaskMissingError",
    "capture_names",
    "dashboard_link",
    "default_workers",
    "fit_many",
    "fit_one",
    "input_hash",
    "local_cluster",
]

BATCH_FORMAT = "roughtorch.batch/1"
#: The models of ``--model`` (roughtorch.mapping).
MODELS = ("ward", "beckmann", "ggx", "blinn_phong", "ashikhmin_shirley")
#: fit options accepted by :func:`fit_many` and their defaults (those of ``roughtorch fit``).
FIT_OPTIONS: dict[str, Any] = {"method": "auto", "device": "cpu", "tile": 256, "series": "lstsq", "previews": True,
                               "model": None, "refine": False, "refine_iterations": 60}
_HASH_FORMAT = "roughtorch.batch-hash/1"
_RESERVED = {"batch.json"}


class DaskMissingError(RoughtorchError, ImportError):
    """``dask[distributed]`` is not installed (``pip install 'roughtorch[batch]'``).

    Examples:
        >>> issubclass(DaskMissingError, ImportError) and issubclass(DaskMissingError, RoughtorchError)
        True
    """


def _distributed():
    try:
        import distributed
    except ImportError:
        raise DaskMissingError("roughtorch batch needs Dask: pip install 'roughtorch[batch]' "
                               "(or pip install 'dask[distributed]>=2023')") from None
    return distributed


def default_workers() -> int:
    """The cores this process may use (``sched_getaffinity``, else ``os.cpu_count()``).

    Examples:
        >>> default_workers() >= 1
        True
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


# ------------------------------------------------------------------------------------------ names
def _capture_dir(path: str | Path) -> Path:
    p = Path(path).expanduser().resolve()
    return p.parent if p.name == "capture.json" else p


def _safe(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._+-]", "_", name).lstrip(".")
    return s or "capture"


def capture_names(paths: Iterable[str | Path]) -> list[tuple[str, Path]]:
    """Unique output names for capture folders (module docstring), in the order given, duplicates of one
    resolved folder dropped.  ``-> [(name, folder), ...]``.

    Examples:
        >>> [n for n, _ in capture_names(["/data/a/cap", "/data/b/cap", "/data/c", "/data/c/capture.json"])]
        ['a__cap', 'b__cap', 'c']
    """
    dirs: list[Path] = []
    for p in paths:
        d = _capture_dir(p)
        if d not in dirs:
            dirs.append(d)
    depth = {d: 1 for d in dirs}

    def name(d: Path) -> str:
        parts = d.parts[1:] if d.anchor else d.parts
        return "__".join(_safe(x) for x in parts[-depth[d]:]) if parts else "capture"

    while True:  # grow the suffix of each clashing group until the names differ or the paths run out
        groups: dict[str, list[Path]] = {}
        for d in dirs:
            groups.setdefault(name(d), []).append(d)
        grow = [d for g in groups.values() if len(g) > 1 for d in g if depth[d] < len(d.parts) - 1]
        if not grow:
            break
        for d in grow:
            depth[d] += 1
    final_names = [name(d) for d in dirs]
    for d in dirs:  # names only sanitising made equal ("a b", "a_b"): back to the folder name, numbered below
        if final_names.count(name(d)) > 1:
            depth[d] = 1
    taken: dict[str, Path] = {}
    final: dict[Path, str] = {}
    for d in sorted(dirs, key=str):  # anything still clashing (or reserved): numbered in sorted path order
        base = n = name(d)
        k = 1
        while n in taken or n in _RESERVED:
            k += 1
            n = f"{base}-{k}"
        taken[n] = d
        final[d] = n
    return [(final[d], d) for d in dirs]


# ------------------------------------------------------------------------------------------ hashing
def _referenced_files(cap) -> list[Path]:
    files = [e.file for e in cap.images]
    for p in (cap.mask, cap.lights_file):
        if p is not None:
            files.append(p)
    if isinstance(cap.dark, Mapping):
        files.extend(cap.dark.values())
    elif cap.dark is not None:
        files.append(cap.dark)
    return sorted({Path(p) for p in files}, key=str)


def input_hash(capture, options: Mapping[str, Any]) -> str:
    """SHA-256 (hex) identifying a fit's inputs: capture.json's content, ``(path, size, mtime_ns)`` of every
    file the manifest references (paths relative to the capture folder where inside it), the fit
    ``options`` (JSON-serialisable) and the roughtorch version.

    Args:
        capture: a :class:`~roughtorch.io.capture.Capture` or its folder / capture.json path.
    Raises:
        CaptureError: the capture is malformed (from :func:`~roughtorch.io.capture.load_capture`).

    Examples:
        >>> import tempfile
        >>> from roughtorch.sim import example_capture
        >>> path = example_capture()
        >>> h = input_hash(path, {"method": "auto"})
        >>> len(h), h == input_hash(path.parent, {"method": "auto"}), h == input_hash(path, {"method": "full"})
        (64, True, False)
    """
    from . import __version__
    from .io.capture import Capture, load_capture

    cap = capture if isinstance(capture, Capture) else load_capture(capture)
    files = []
    for f in _referenced_files(cap):
        st = f.stat()
        try:
            rel = f.relative_to(cap.root).as_posix()
        except ValueError:
            rel = str(f)
        files.append([rel, st.st_size, st.st_mtime_ns])
    payload = {"format": _HASH_FORMAT, "roughtorch": __version__,
               "manifest_sha256": hashlib.sha256(Path(cap.path).read_bytes()).hexdigest(),
               "files": files, "options": dict(options)}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# ------------------------------------------------------------------------------------------ options
def _check_options(fit_options: Mapping[str, Any]) -> tuple[dict, Callable | None]:
    """Validate ``fit_options`` -> (JSON-serialisable options with defaults, postprocess or None)."""
    from .estimator import METHODS
    from .io.responses import SERIES_METHODS

    opts = dict(fit_options)
    post = opts.pop("postprocess", None)
    unknown = sorted(set(opts) - set(FIT_OPTIONS))
    if unknown:
        raise RoughtorchError(f"fit_many: unknown fit option(s) {unknown}; expected some of {sorted(FIT_OPTIONS)} "
                              "or postprocess")
    o = {**FIT_OPTIONS, **opts}
    if o["method"] not in METHODS:
        raise RoughtorchError(f"--method: expected one of {', '.join(METHODS)}, got {o['method']!r}")
    if o["series"] not in SERIES_METHODS:
        raise RoughtorchError(f"--polarizer-fit: expected one of {', '.join(SERIES_METHODS)}, got {o['series']!r}")
    if isinstance(o["tile"], bool) or not isinstance(o["tile"], int) or o["tile"] < 1:
        raise RoughtorchError(f"--tile: expected a positive number of pixels, got {o['tile']!r}")
    if not isinstance(o["device"], str) or not re.fullmatch(r"cpu|cuda(:\d+)?", o["device"]):
        raise RoughtorchError(f"--device: expected cpu, cuda or cuda:N, got {o['device']!r}")
    if o["model"] is not None and o["model"] not in MODELS:
        raise RoughtorchError(f"--model: expected one of {', '.join(MODELS)}, got {o['model']!r}")
    if o["refine"] and o["model"] is None:
        raise RoughtorchError("--refine: needs --model (it refines the model's parameters)")
    ri = o["refine_iterations"]
    if isinstance(ri, bool) or not isinstance(ri, int) or ri < 1:
        raise RoughtorchError(f"--refine-iterations: expected a positive integer, got {ri!r}")
    o["previews"] = bool(o["previews"])
    o["refine"] = bool(o["refine"])
    if post is not None:
        if not callable(post):
            raise RoughtorchError(f"fit_many: postprocess must be callable, got {type(post).__name__}")
        # the hook is part of the options' identity (by name: its code cannot be hashed reliably)
        o["postprocess"] = f"{getattr(post, '__module__', '?')}.{getattr(post, '__qualname__', repr(post))}"
    return o, post


# ------------------------------------------------------------------------------------------ one task
def _read_report(dst: Path) -> dict | None:
    try:
        rep = json.loads((dst / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(rep, dict) or rep.get("format") != "roughtorch.report/1":
        return None
    if not isinstance(rep.get("batch"), dict):  # a fit's report without (or with a garbled) batch section
        rep["batch"] = {}
    return rep


def _outputs_complete(dst: Path, rep: dict) -> bool:
    """Every map the report's batch section lists (the fit's and the postprocess's) is there."""
    maps = rep["batch"].get("maps")
    return isinstance(maps, dict) and bool(maps) and all((dst / f"{stem}.exr").is_file() for stem in maps)


def _worker_address() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return None


def fit_one(path: str, name: str, dst: str, options: Mapping[str, Any], postprocess: Callable | None = None,
            force: bool = False, torch_threads: int | None = None) -> dict:
    """Fit one capture into ``dst`` unless its outputs are complete for the same :func:`input_hash`
    (the Dask task of :func:`fit_many`; plain Python, usable without Dask).  Returns the table row.

    Bad input (a RoughtorchError) gives a ``failed`` row; any other exception propagates (Dask retries).

    Examples:
        >>> import tempfile
        >>> from roughtorch.sim import example_capture
        >>> path = example_capture()
        >>> import os
        >>> out = os.path.join(tempfile.mkdtemp(), "cap")
        >>> options = dict(FIT_OPTIONS, previews=False)
        >>> row = fit_one(str(path.parent), "cap", out, options)
        >>> row["status"], row["method"], row["valid_fraction"]
        ('ok', 'full', 1.0)
        >>> fit_one(str(path.parent), "cap", out, options)["status"]  # same inputs, complete outputs
        'skipped'
    """
    import torch

    from .io.capture import load_capture
    from .pipeline import fit, model_maps_postprocess

    t0 = time.perf_counter()
    if torch_threads is not None and torch.get_num_threads() != torch_threads:
        torch.set_num_threads(int(torch_threads))
    out = Path(dst)
    row: dict[str, Any] = {"name": name, "path": str(path), "output": str(out), "status": "failed", "method": None,
                           "valid_fraction": None, "timings": {}, "worker": _worker_address(), "error": None}
    try:
        cap = load_capture(path)
        h = input_hash(cap, options)
        prev = _read_report(out)
        if not force and prev is not None and prev["batch"].get("input_hash") == h \
                and _outputs_complete(out, prev):
            method = prev.get("method")
            row.update(status="skipped", method=method.get("name") if isinstance(method, dict) else None,
                       valid_fraction=prev.get("valid_fraction"),
                       timings={"task_s": round(time.perf_counter() - t0, 4)})
            return row
        if prev is None and not force and out.is_dir() and any(out.iterdir()):
            raise RoughtorchError(f"{out}: holds files that are not a roughtorch fit output: remove them or pass "
                                  "--force to replace them")
        model_post = None
        if options.get("model"):
            model_post = model_maps_postprocess(options["model"], device=options["device"],
                                                refine=options["refine"],
                                                refine_iterations=options["refine_iterations"])

        def post(res) -> None:
            if model_post is not None:
                model_post(res)
            if postprocess is not None:
                postprocess(res)
            res.report["batch"] = {"name": name, "input_hash": h, "options": dict(options),
                                   "maps": {k: list(v) for k, v in res.channels.items()},
                                   "hash_of": "capture.json content, size and mtime of each file it references, "
                                              "fit options, roughtorch version"}

        res = fit(path, out, method=options["method"], device=options["device"], quiet=True,
                  overwrite=out.exists(), tile=options["tile"], series=options["series"],
                  previews=options["previews"], postprocess=post)
        timings = dict(res.report.get("timings", {}))
        timings["task_s"] = round(time.perf_counter() - t0, 4)
        row.update(status="ok", method=res.method, valid_fraction=res.report.get("valid_fraction"), timings=timings)
    except RoughtorchError as err:
        row["error"] = " ".join(str(err).split())
        row["timings"] = {"task_s": round(time.perf_counter() - t0, 4)}
    return row


# ------------------------------------------------------------------------------------------ the batch
def local_cluster(workers: int | None = None, *, allowed_failures: int = 2, quiet: bool = True):
    """A :class:`distributed.LocalCluster` of ``workers`` (default: the cores) single-threaded worker
    processes with nannies (a killed worker is restarted), the dashboard on a free port when bokeh is
    installed, ``allowed-failures`` worker deaths per task before it is given up, and one task at a time
    per worker (``worker-saturation`` 1.0: a dying worker takes no queued capture down with it)."""
    import logging

    _distributed()
    import dask
    from distributed import LocalCluster

    n = default_workers() if workers is None else int(workers)
    # worker-saturation 1.0: a worker holds only the task it runs (Dask's default 1.1 queues a second one on a
    # single-threaded worker), so a worker's death counts against no other capture's allowed failures
    with dask.config.set({"distributed.scheduler.allowed-failures": int(allowed_failures),
                          "distributed.scheduler.worker-saturation": 1.0}):
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                            silence_logs=logging.ERROR if quiet else logging.WARNING)


def dashboard_link(client) -> str | None:
    """The dashboard URL, or None when the scheduler serves none, or only the page saying that bokeh is missing
    (the dashboard needs ``bokeh>=3.1`` on the scheduler).

    Examples:
        >>> class NoDashboard:  # a client whose scheduler serves no dashboard
        ...     dashboard_link = "http://127.0.0.1:8787/status"
        ...     def scheduler_info(self):
        ...         return {"services": {}}
        ...     def run_on_scheduler(self, fn):
        ...         return fn()
        >>> dashboard_link(NoDashboard()) is None
        True
    """
    try:
        services = client.scheduler_info().get("services", {})
        # a lambda pickles by value: the scheduler needs no roughtorch to run it
        has_bokeh = client.run_on_scheduler(
            lambda: __import__("importlib.util").util.find_spec("bokeh") is not None)
    except Exception:  # noqa: BLE001 - a scheduler that refuses run_on_scheduler: trust its services
        services, has_bokeh = {"dashboard": True}, True
    return client.dashboard_link if "dashboard" in services and has_bokeh else None


def _clean_leftovers(out: Path, names: Iterable[str]) -> None:
    """Remove hidden ``.<name>.tmp-*`` / ``.<name>.old-*`` folders that killed tasks left in ``out``."""
    for n in names:
        for pat in (f".{n}.tmp-*", f".{n}.old-*"):
            for p in out.glob(pat):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)


def _write_table(out: Path, doc: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".batch.json.", dir=out)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=2, allow_nan=False, default=str)
            f.write("\n")
        os.replace(tmp, out / "batch.json")
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _failed_row(name: str, path: Path, dst: Path, err: BaseException) -> dict:
    from distributed import KilledWorker

    if isinstance(err, KilledWorker):
        msg = f"worker died while fitting, {err.allowed_failures + 1} time(s) (KilledWorker)"
    else:
        msg = f"internal error: {type(err).__name__}: {err}"
    return {"name": name, "path": str(path), "output": str(dst), "status": "failed", "method": None,
            "valid_fraction": None, "timings": {}, "worker": None, "error": " ".join(msg.split())}


def _check_cluster_args(retries, workers, torch_threads, existing_cluster: bool) -> None:
    """:func:`fit_many`'s cluster arguments (RoughtorchError naming the option)."""
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise RoughtorchError(f"--retries: expected a non-negative integer, got {retries!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise RoughtorchError(f"--workers: expected a positive integer, got {workers!r}")
    if workers is not None and existing_cluster:
        raise RoughtorchError("--workers: sizes the local cluster only; an existing scheduler has its own workers")
    if torch_threads is not None and (not isinstance(torch_threads, int) or torch_threads < 1):
        raise RoughtorchError(f"torch_threads: expected a positive integer, got {torch_threads!r}")


def _connect(scheduler: str | None, workers: int | None, retries: int, torch_threads: int | None,
             connect_timeout: float):
    """A client of ``scheduler``, or of a new local cluster: ``(client, local cluster or None, torch_threads)``
    (on the local cluster ``torch_threads`` defaults to ``cores // workers``)."""
    from distributed import Client

    if scheduler:
        try:
            return Client(scheduler, timeout=connect_timeout), None, torch_threads
        except (OSError, ValueError, TypeError) as err:
            raise RoughtorchError(f"--scheduler: cannot connect to {scheduler!r}: "
                                  f"{' '.join(str(err).split())}") from None
    cluster = local_cluster(workers, allowed_failures=retries)
    try:
        client = Client(cluster)
    except BaseException:
        cluster.close()
        raise
    if torch_threads is None:
        torch_threads = max(1, default_workers() // len(cluster.workers))
    return client, cluster, torch_threads


def _new_table(client, out: Path, options: dict, force: bool, named) -> tuple[dict, list[dict]]:
    """batch.json's document at the start (no rows finished) and its ``pending`` rows."""
    started = datetime.now(UTC).isoformat(timespec="seconds")
    doc = {"format": BATCH_FORMAT, "out": str(out), "options": options, "force": bool(force),
           "scheduler": client.scheduler_info().get("address"), "workers": len(client.nthreads()),
           "started": started, "finished": None, "summary": {}, "captures": []}
    rows: list[dict] = [{"name": n, "path": str(d), "output": str(out / n), "status": "pending", "method": None,
                         "valid_fraction": None, "timings": {}, "worker": None, "error": None} for n, d in named]
    return doc, rows


# long: the batch's setup, submission and collection in order; 22-line docstring
def fit_many(
    paths: Sequence[str | Path],
    out: str | Path,
    client=None,
    *,
    force: bool = False,
    retries: int = 2,
    scheduler: str | None = None,
    workers: int | None = None,
    torch_threads: int | None = None,
    progress: bool = False,
    on_start: Callable[[Any], None] | None = None,
    connect_timeout: float = 10.0,
    **fit_options,
) -> list[dict]:
    """Fit every capture of ``paths`` into ``out/<name>/`` as Dask tasks (module docstring); returns the table.

    Args:
        paths: capture folders (or their capture.json files).
        out: the output folder (made if missing; its parent must exist).
        client: a :class:`distributed.Client` to use (left open); else ``scheduler`` or a new local cluster.
        force: refit captures whose outputs are already complete.
        retries: re-runs of a task after an unexpected exception, and worker deaths allowed per task on the
            local cluster made here.
        scheduler: address of a running scheduler (``tcp://host:8786``).
        workers: worker processes of the local cluster (default: the cores).
        torch_threads: torch threads per task (default: ``cores // workers`` on the local cluster, left to
            the workers' settings on an existing cluster).
        progress: a tqdm bar over captures on stderr (when it is a terminal).
        on_start: called with the client once connected (the CLI prints the dashboard address).
        **fit_options: ``method``, ``device``, ``tile``, ``series``, ``previews``, ``model``, ``refine``,
            ``refine_iterations`` (as ``roughtorch fit``; :data:`FIT_OPTIONS`) and ``postprocess`` (a
            picklable ``FitResult -> None`` hook run after the model maps, before writing).

    Raises:
        RoughtorchError: bad arguments (nothing is written); DaskMissingError without dask[distributed].
    """
    paths = list(paths)
    if not paths:
        raise RoughtorchError("no CAPTURE_DIR given: expected one or more capture folders")
    options, post = _check_options(fit_options)
    _check_cluster_args(retries, workers, torch_threads, client is not None or bool(scheduler))
    out = Path(out).expanduser()
    if out.exists() and not out.is_dir():
        raise RoughtorchError(f"{out}: --out: exists and is not a folder")
    if not out.resolve().parent.is_dir():
        raise RoughtorchError(f"{out}: --out: parent folder {out.resolve().parent} does not exist")
    named = capture_names(paths)
    _distributed()

    own_client = own_cluster = None
    try:
        if client is None:
            own_client, own_cluster, torch_threads = _connect(scheduler, workers, retries, torch_threads,
                                                              connect_timeout)
            client = own_client
        out.mkdir(exist_ok=True)
        out = out.resolve()
        if on_start is not None:
            on_start(client)
        _clean_leftovers(out, (n for n, _ in named))
        doc, rows = _new_table(client, out, options, force, named)
        token = uuid.uuid4().hex[:8]
        futures = [client.submit(fit_one, str(d), n, str(out / n), options, post, bool(force), torch_threads,
                                 key=f"roughtorch-fit-{n}-{token}", retries=retries, pure=False) for n, d in named]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            _collect(futures, index, named, rows, doc, out, progress)
        except BaseException:  # interrupted: do not leave the tasks running on a shared cluster
            client.cancel(futures)
            raise
        doc.update(captures=rows, summary=_summary(rows),
                   finished=datetime.now(UTC).isoformat(timespec="seconds"))
        _write_table(out, doc)
        return rows
    finally:
        if own_client is not None:
            own_client.close()
        if own_cluster is not None:
            own_cluster.close()
        if out.is_dir():
            _clean_leftovers(out, (n for n, _ in named))


def _collect(futures, index, named, rows, doc, out: Path, progress: bool) -> None:
    """Fill ``rows`` as the tasks finish, rewriting batch.json after each; a tqdm bar over captures."""
    from distributed import as_completed
    from tqdm import tqdm

    with tqdm(total=len(rows), unit="capture", desc="captures", file=sys.stderr, leave=False,
              disable=not progress or not sys.stderr.isatty()) as bar:
        for fut in as_completed(futures):
            i = index[fut.key]
            n, d = named[i]
            try:
                rows[i] = fut.result()
            except Exception as err:  # noqa: BLE001 - retries spent or the worker died too often
                rows[i] = _failed_row(n, d, out / n, err)
            fut.release()
            doc["captures"] = rows
            doc["summary"] = _summary(rows)
            _write_table(out, doc)
            bar.update(1)
            bar.set_postfix_str(f"{n}: {rows[i]['status']}")


def _summary(rows: Sequence[dict]) -> dict:
    return {s: sum(r["status"] == s for r in rows) for s in ("ok", "skipped", "failed", "pending")}
