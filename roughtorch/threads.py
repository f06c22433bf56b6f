"""Worker threads whose torch ops run single-threaded: parallelism across blocks of pixels, not inside ops.

The per-pixel path works on blocks small enough to stay in the cache; splitting each of their small ops
over OpenMP threads costs a barrier per op, and on a loaded machine a barrier waits for a descheduled
thread (milliseconds per op).  Running whole blocks (estimator blocks, ``roughtorch fit`` tiles) on a pool
of workers that each run their ops on one thread uses every core without barriers.  torch releases the
GIL inside its ops, so the workers overlap.  Each task makes sure its worker runs one thread
(``torch.set_num_threads(1)``); OpenMP may share that setting with the calling thread, whose own
``torch.get_num_threads()`` is restored when the work is done.

:func:`block_pixels` is the one rule for how long those blocks are; :func:`compile_block` and
:func:`run_compiled` the one way a block is compiled and run through ``torch.compile`` (``compile_blocks`` of
the estimator and the cone diffuse solve, the compiled standard errors).
"""
from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import TypeVar

import torch

from .statistics import exporting

__all__ = ["worker_pool", "map_in_workers", "block_pixels", "cpu_inference", "Workspace", "compile_block",
           "run_compiled"]

T = TypeVar("T")
R = TypeVar("R")

def block_pixels(limit: int, N: int, *tensors) -> int:
    """Pixels per block of a per-pixel chain over ``N`` rows: ``limit`` on the CPU in inference, else ``N``
    (one block): ``limit <= 0``, another device (``tensors[0]``'s), autograd through any of ``tensors``
    (None allowed), ``torch.compile`` tracing or graph export.

    Example:
        >>> x = torch.zeros(1, 3, 10)
        >>> block_pixels(4, 10, x), block_pixels(0, 10, x), block_pixels(4, 10, x.requires_grad_())
        (4, 10, 10)
    """
    if limit <= 0 or not cpu_inference(*tensors):
        return N
    return min(N, limit)


def cpu_inference(*tensors) -> bool:
    """True where a per-pixel chain runs eagerly on the CPU in inference: ``tensors[0]`` on the CPU, no
    autograd through any of ``tensors`` (None allowed), no ``torch.compile`` tracing, no graph export.

    Example:
        >>> x = torch.zeros(2)
        >>> cpu_inference(x, None), cpu_inference(x.requires_grad_())
        (True, False)
    """
    x = tensors[0]
    return not (x.device.type != "cpu" or torch.compiler.is_compiling() or exporting()
                or (torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)))


class Workspace(threading.local):
    """Buffers a thread reuses for the large intermediates of its pixel blocks, by name.

    A block's largest temporaries (the standard errors' ``(B, k, P, n)`` gradient rows and their products
    with the operator, some 10 MB each for a 256² tile) are fresh allocations in eager torch.  Where glibc
    had handed such sizes back to the system, every block paid their page faults again: in a process that
    called the standard errors on one 256² tile repeatedly, 12k faults and half the tile's CPU time (37 -> 19
    ms, full method); ``scripts/bench_uncertainty.py``'s process, whose heap keeps them, shows no change.
    :meth:`take` returns a view of a flat buffer kept per thread and name, grown when a larger one is asked for.

    What :meth:`take` returns is overwritten by the next :meth:`take` of the same name in the same thread:
    use it for temporaries of one block only, and only in eager CPU inference (:func:`cpu_inference`;
    ``out=`` arguments do not record autograd, and a traced graph must not capture a buffer).

    Example:
        >>> work = Workspace()
        >>> a = work.take("h", (2, 3), torch.zeros(1))
        >>> b = work.take("h", (3,), torch.zeros(1))  # the same memory, a smaller view
        >>> a.shape, b.shape, a.data_ptr() == b.data_ptr()
        (torch.Size([2, 3]), torch.Size([3]), True)
    """

    def __init__(self) -> None:
        self.buffers: dict[str, torch.Tensor] = {}

    def take(self, name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """An uninitialised contiguous tensor of ``shape`` with ``like``'s dtype and device.

        A buffer made under :func:`torch.inference_mode` is an inference tensor, which cannot be written
        outside it: such a buffer is replaced when asked for outside inference mode (a fit's tiles run in
        inference mode, a later call of the same worker may run under ``no_grad`` only)."""
        n = 1
        for d in shape:
            n *= int(d)
        buf = self.buffers.get(name)
        if (buf is None or buf.numel() < n or buf.dtype != like.dtype or buf.device != like.device
                or (buf.is_inference() and not torch.is_inference_mode_enabled())):
            buf = self.buffers[name] = torch.empty(n, dtype=like.dtype, device=like.device)
        return buf[:n].view(shape)

    def clear(self) -> None:
        """Drop this thread's buffers."""
        self.buffers.clear()


def compile_block(fn: Callable[..., R], **options) -> Callable[..., R]:
    """``torch.compile(fn)`` for blocks that run on :func:`worker_pool` workers: inductor's C++ wrapper
    (``options={"cpp_wrapper": True}``) and automatic dynamic shapes (``dynamic=None``).

    A block is a slice of its tile's rows, so its strides follow the tile's size, which changes at an
    image's edges.  With ``dynamic=False`` every tile size compiled anew (four compiles for a 24 MP fit at
    ``--tile 1024``, 2 s each with inductor's cache warm, ~17 s cold); with automatic dynamic shapes the
    second size compiles once with those strides symbolic and no later size compiles
    (``tests/test_fast_path.py``).  The block's length stays static: callers compile only full-size blocks.

    The C++ wrapper runs the whole compiled block with the GIL released.  With inductor's default Python
    wrapper each fused kernel is called from Python holding the GIL, so two workers' kernels ran one at a
    time: on the 2-core machines two workers gave 1.2-1.4x one worker's speed for the estimator's block,
    and 1.8-1.9x with the C++ wrapper (3.3-3.5 against 4.3-4.9 ms per 131072-pixel block).  The first
    compile of a block takes 10-15 s on 2 cores, 1.5 s once inductor has cached it on disk.  ``options``
    override these defaults (``options={"options": {...}}`` replaces inductor's options).

    Example:
        >>> f = compile_block(lambda x: x + 1)  # compiles on its first call
        >>> callable(f)
        True
    """
    return torch.compile(fn, **{"dynamic": None, "options": {"cpp_wrapper": True}, **options})


def run_compiled(owner, eager: Callable[..., R], args: tuple, name: str) -> R:
    """``owner._compiled(*args)`` (a ``torch.compile`` d block function); if that fails (no C++ toolchain, an
    inductor limitation) warn once, set ``owner._compiled = None`` so later blocks stay eager, and return
    ``eager(*args)``.  ``name`` is the class whose ``compile_blocks`` turned compilation on.

    Example:
        >>> class Owner:
        ...     _compiled = None
        >>> o = Owner()
        >>> o._compiled = lambda x: 1 / 0  # a compile that fails when it runs
        >>> import warnings
        >>> with warnings.catch_warnings(record=True) as w:
        ...     warnings.simplefilter("always")
        ...     run_compiled(o, lambda x: x + 1, (1,), "Owner"), o._compiled, str(w[0].message)[:40]
        (2, None, 'Owner.compile_blocks: torch.compile fail')
    """
    try:
        return owner._compiled(*args)
    except Exception as e:  # noqa: BLE001 -- no C++ toolchain, or an inductor limitation: warn once, stay eager
        import warnings

        owner._compiled = None
        warnings.warn(f"{name}.compile_blocks: torch.compile failed ({type(e).__name__}: "
                      f"{str(e).splitlines()[0] if str(e) else ''}); running eagerly", RuntimeWarning, stacklevel=3)
        return eager(*args)


_POOLS: dict[int, ThreadPoolExecutor] = {}
_PREFIX = "roughtorch-worker"


def _init() -> None:
    torch.set_num_threads(1)


def worker_pool(threads: int) -> ThreadPoolExecutor:
    """The process-wide pool of ``threads`` single-threaded torch workers (created on first use).

    Examples:
        >>> worker_pool(2) is worker_pool(2), worker_pool(2).submit(torch.get_num_threads).result()
        (True, 1)
    """
    threads = max(1, int(threads))
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix=_PREFIX, initializer=_init)
    return _POOLS[threads]


def map_in_workers(fn: Callable[[T], R], items: Iterable[T], threads: int | None = None,
                   done: Callable[[R], None] | None = None) -> list[R]:
    """``[fn(x) for x in items]`` on :func:`worker_pool` workers, in the caller's grad/inference mode.

    ``threads`` defaults to the caller's ``torch.get_num_threads()``; with 1, or when called from a worker,
    the items run in the calling thread.  ``done(result)`` is called in the calling thread as results arrive
    (e.g. a progress bar).  Exceptions propagate.

    Examples:
        >>> map_in_workers(lambda x: x * x, [1, 2, 3], threads=2)  # results in item order
        [1, 4, 9]
    """
    items = list(items)
    threads = torch.get_num_threads() if threads is None else threads
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()
    if threads <= 1 or not items or threading.current_thread().name.startswith(_PREFIX):
        out = []
        for x in items:
            out.append(fn(x))
            if done is not None:
                done(out[-1])
        return out

    def run(x):
        if torch.get_num_threads() != 1:  # the caller may have changed the setting since the worker started
            torch.set_num_threads(1)
        with torch.inference_mode(inference), torch.set_grad_enabled(grad):
            return fn(x)

    pool = worker_pool(threads)
    caller = torch.get_num_threads()
    try:
        futures = {pool.submit(run, x): i for i, x in enumerate(items)}
        results: list = [None] * len(items)
        for f in as_completed(futures):
            results[futures[f]] = f.result()
            if done is not None:
                done(results[futures[f]])
    finally:  # OpenMP may share the workers' setting with this thread: give it back its own
        if torch.get_num_threads() != caller:
            torch.set_num_threads(caller)
    return results
