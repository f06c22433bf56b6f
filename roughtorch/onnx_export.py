"""``torch.onnx.export(dynamo=True)`` as every graph of this package is exported: :func:`export_onnx`.

torch's exporter runs onnxscript's graph optimizer (constant folding, then a set of pattern rewrites, then
clean-up passes).  :func:`export_onnx` runs it without two kinds of its default rewrites; the other rewrites
and passes run as torch runs them.

- ``SlicesSplit`` (several ``Slice`` nodes of one tensor into one ``Split``) is slow: it searches the whole
  graph for each ``Slice`` it tries, and this package's graphs slice their row tensors everywhere.  On the
  whole-capture graph of an LCD capture with RAW images (``roughtorch export``, ~10k nodes before
  optimizing) it took 113 of the optimizer's 126 s, while the export itself took 80 s, and it rewrote
  nothing in the graphs measured (that capture graph: the same op sequence with and without it; the
  estimator's full and limited graphs: the same node counts and bit-identical onnxruntime maps).  That
  capture's ``roughtorch export`` took 89 s instead of 254 s.
- The no-op rules ``x + 0``, ``x - 0``, ``x * 1``, ``x / 1`` are wrong for this package's graphs: they match
  their constant within a tolerance (``math.isclose``, ``abs_tol=1e-8``, ``rel_tol=1e-5``), so they deleted
  ``n2 - eps**2`` in :func:`~roughtorch.statistics.safe_normalize` (``eps**2`` = 1.4e-14 in float32) and the
  ``+ 1e-19`` guards of the 2x2 eigensolve.  Exported graphs then returned non-unit "normals" for pixels
  whose moments are below ~1e-7 (a diffuse normal of length 2e-6 at responses of 1e-12, reported valid),
  where eager torch masks them (``tests/test_onnx_export.py``, responses from 1e-40 to 1e38).  Leaving
  them out adds 20 nodes (the restored subtractions and additions) to the full estimator's 666.

Requires onnx and onnxscript (the ``test`` extra), as any export does.
"""
from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import torch

__all__ = ["export_onnx", "rewrites_filtered"]

_RULES_LOCK = threading.RLock()  # onnxscript's rule list is module state (rewrites_filtered)


def _left_out() -> list:
    """The default rules :func:`rewrites_filtered` leaves out (module docstring), those this onnxscript has."""
    out = []
    try:
        from onnxscript.rewriter.rules.common import slice_split_rule

        out.append(slice_split_rule)
    except ImportError:
        pass
    try:
        from onnxscript.rewriter.rules.common import _no_op

        keep = {id(getattr(_no_op, n, None)) for n in ("dropout_zero_rule", "dropout_inference_rule")}
        out += [r for r in _no_op.rules if id(r) not in keep]  # x + 0, x - 0, x * 1, x / 1 (and commuted)
    except (ImportError, AttributeError, TypeError):
        pass
    return out


@contextlib.contextmanager
def rewrites_filtered() -> Iterator[None]:
    """Inside: onnxscript's default rewrite rules without ``SlicesSplit`` and without the tolerant no-op rules
    (module docstring).

    An onnxscript without those rules, or that keeps its defaults elsewhere, is left as it is.  The rules are
    onnxscript's module state, so the block holds a process-wide lock: exports in two threads run one after
    the other (tracing holds the GIL anyway).

    Example:
        >>> import onnxscript.rewriter as rewriter
        >>> before = len(rewriter._DEFAULT_REWRITE_RULES)
        >>> with rewrites_filtered():
        ...     inside = len(rewriter._DEFAULT_REWRITE_RULES)
        >>> before - inside, len(rewriter._DEFAULT_REWRITE_RULES) == before  # SlicesSplit, 6 no-op rules
        (7, True)
    """
    try:
        import onnxscript.rewriter as rewriter
    except ImportError:
        yield
        return
    with _RULES_LOCK:
        rules = getattr(rewriter, "_DEFAULT_REWRITE_RULES", None)
        if rules is None:
            yield
            return
        left_out = {id(r) for r in _left_out()}
        rewriter._DEFAULT_REWRITE_RULES = type(rules)(r for r in rules if id(r) not in left_out)
        try:
            yield
        finally:
            rewriter._DEFAULT_REWRITE_RULES = rules


def export_onnx(module: torch.nn.Module, args: tuple, **kwargs):
    """``torch.onnx.export(module, args, dynamo=True, **kwargs)`` with :func:`rewrites_filtered`, quietly
    (``verbose`` False unless given; the exporter's warnings about its own internals muted,
    :func:`_exporter_chatter_muted`); returns the ``ONNXProgram``.

    Example:
        >>> class Twice(torch.nn.Module):
        ...     def forward(self, x):
        ...         return 2.0 * x
        >>> program = export_onnx(Twice().eval(), (torch.ones(3),), verbose=False)
        >>> [node.op_type for node in program.model.graph]
        ['Mul']
    """
    kwargs.setdefault("verbose", False)  # torch's "[torch.onnx] Obtain model graph ..." progress lines on stdout
    with rewrites_filtered(), _exporter_chatter_muted():
        return torch.onnx.export(module, args, dynamo=True, **kwargs)


_CHATTER = (r".*will not be used, since it shares the same shape constraints with another axis",
            r".*isinstance\(treespec, LeafSpec\)` is deprecated")
"""Warnings torch's exporter gives about its own internals on every export of these graphs (a dynamic axis
named twice, a pytree deprecation): nothing a user of ``roughtorch export`` can act on."""


@contextlib.contextmanager
def _exporter_chatter_muted() -> Iterator[None]:
    """Mute :data:`_CHATTER` and the registry's "torchvision is not installed" log lines during an export
    (other warnings still show); the caller's filters and log level are restored on exit."""
    import logging
    import warnings

    log = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            for message in _CHATTER:
                warnings.filterwarnings("ignore", message=message)
            yield
    finally:
        log.setLevel(level)
