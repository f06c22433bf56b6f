"""``torch.onnx.export(dynamo=True)`` as every graph of this package is exported: :func:`export_onnx`.

torch's exporter runs onnxscript's graph optimizer (constant folding, then a set of pattern rewrites, then
clean-up passes).  One of its default rewrites, ``SlicesSplit`` (several ``Slice`` nodes of one tensor into
one ``Split``), searches the whole graph for each ``Slice`` it tries, and this package's graphs slice their
row tensors everywhere: on the whole-capture graph of an LCD capture with RAW images (``roughtorch export``,
~10k nodes before optimizing) it took 113 of the optimizer's 126 s, while the export itself took 80 s.  It
rewrote nothing in the graphs measured (that capture graph: the same op sequence with and without it; the
estimator's full and limited graphs: the same node counts and bit-identical onnxruntime maps), so
:func:`export_onnx` runs the optimizer without it; the other rewrites and passes run as torch runs them.
That capture's ``roughtorch export`` took 89 s instead of 254 s.

Requires onnx and onnxscript (the ``test`` extra), as any export does.
"""
from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import torch

__all__ = ["export_onnx", "slow_rewrites_removed"]

_RULES_LOCK = threading.RLock()  # onnxscript's rule list is module state (slow_rewrites_removed)


@contextlib.contextmanager
def slow_rewrites_removed() -> Iterator[None]:
    """Inside: onnxscript's default rewrite rules without ``SlicesSplit`` (module docstring).

    An onnxscript without that rule, or that keeps its defaults elsewhere, is left as it is (the export is
    then as slow as torch's own, never different).  The rules are onnxscript's module state, so the block
    holds a process-wide lock: exports in two threads run one after the other (tracing holds the GIL
    anyway).

    Example:
        >>> import onnxscript.rewriter as rewriter
        >>> before = len(rewriter._DEFAULT_REWRITE_RULES)
        >>> with slow_rewrites_removed():
        ...     inside = len(rewriter._DEFAULT_REWRITE_RULES)
        >>> before - inside, len(rewriter._DEFAULT_REWRITE_RULES) == before
        (1, True)
    """
    try:
        import onnxscript.rewriter as rewriter
        from onnxscript.rewriter.rules.common import slice_split_rule
    except ImportError:
        yield
        return
    with _RULES_LOCK:
        rules = getattr(rewriter, "_DEFAULT_REWRITE_RULES", None)
        if rules is None:
            yield
            return
        rewriter._DEFAULT_REWRITE_RULES = type(rules)(r for r in rules if r is not slice_split_rule)
        try:
            yield
        finally:
            rewriter._DEFAULT_REWRITE_RULES = rules


def export_onnx(module: torch.nn.Module, args: tuple, **kwargs):
    """``torch.onnx.export(module, args, dynamo=True, **kwargs)`` with :func:`slow_rewrites_removed`; returns
    the ``ONNXProgram``.

    Example:
        >>> class Twice(torch.nn.Module):
        ...     def forward(self, x):
        ...         return 2.0 * x
        >>> program = export_onnx(Twice().eval(), (torch.ones(3),), verbose=False)
        >>> [node.op_type for node in program.model.graph]
        ['Mul']
    """
    with slow_rewrites_removed():
        return torch.onnx.export(module, args, dynamo=True, **kwargs)
