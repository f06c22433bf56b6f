"""The ``roughtorch`` command line (also ``python -m roughtorch``).

Each subcommand lives in its own module ``roughtorch.cli.<name>`` exposing ``add_parser(subparsers)``
(registers its arguments, with ``--help`` text) and ``run(args) -> int``.  Register a new one in
``COMMANDS``.  Exit status: 0 success, 2 bad input (a :class:`~roughtorch.errors.RoughtorchError`, one
line on stderr naming file, field and expectation), 1 internal error; ``--debug`` shows tracebacks.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
from collections.abc import Sequence

from ..errors import RoughtorchError

__all__ = ["main", "entry", "build_parser", "COMMANDS"]

#: Subcommand modules, in the order ``--help`` lists them.
COMMANDS: tuple[str, ...] = ("fit", "export", "info", "demo", "lut", "render", "validate", "simulate", "calib",
                             "batch")


def build_parser() -> argparse.ArgumentParser:
    """The ``roughtorch`` parser with every subcommand of :data:`COMMANDS` (each sets ``_run``).

    Examples:
        >>> args = build_parser().parse_args(["info", "cap", "--no-decode"])
        >>> args.command, args._run.__module__, args.no_decode
        ('info', 'roughtorch.cli.info', True)
    """
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="roughtorch",
        description="Reflectance maps (albedo, normals, specular roughness, anisotropy, tangents) from "
        "polarized spherical gradient / spherical harmonic illumination (Ghosh et al. 2009).",
    )
    parser.add_argument("--version", action="version", version=f"roughtorch {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"{__name__}.{name}")
        p = module.add_parser(sub)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); returns the exit status (0, 2 bad input, 1 internal).

    Examples:
        >>> main(["info", "/nonexistent/capture"])  # bad input: one line on stderr, exit status 2
        2
        >>> main([])  # no command: the help on stderr
        2
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    early = _prefetch_early(argv)
    try:
        return _main(argv)
    finally:
        if early:
            from ..io.prefetch import discard

            discard()  # a prefetch nobody claimed (bad arguments, an error before loading)


def entry() -> None:
    """The console script and ``python -m roughtorch``: :func:`main`, then the process exits with its status
    without tearing the interpreter down.

    When :func:`main` returns every output is complete and in place (atomic writes; temporary folders are
    removed by context managers, and nothing in roughtorch waits for interpreter exit), so the teardown only
    frees memory the kernel reclaims anyway: after a 2064² LCD fit (5.3 s wall on the 2-core machines) it
    took 0.30-0.40 s to free the responses, the maps and torch's state.  Standard output and error are
    flushed first; ``--help``, ``--version`` and argument errors (argparse's ``SystemExit``) exit normally.

    Example:
        >>> import subprocess, sys  # python -m roughtorch runs entry(): the status and the error line come through
        >>> r = subprocess.run([sys.executable, "-m", "roughtorch", "info", "/nonexistent/capture"],
        ...                    capture_output=True, text=True)
        >>> r.returncode, r.stderr.split(":")[0]
        (2, 'roughtorch info')
    """
    status = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can be said on it
            pass
    os._exit(status)


def _prefetch_early(argv: list[str]) -> bool:
    """``fit CAPTURE ...``: start decoding the capture's images before the subcommands (and torch) are imported.

    The capture is the first argument after ``fit`` that names a folder holding ``capture.json`` (or a
    ``.json`` file) and is not the value of ``--out``; the loader claims the prefetch only if it loads that
    same capture (:func:`roughtorch.io.prefetch.claim`), so a wrong guess costs idle decoding, never a wrong
    result.  OpenEXR's pool is sized to ``--threads`` (default: all cores) as :func:`roughtorch.pipeline.set_threads`
    would.  Returns whether a prefetch was started.
    """
    import os

    if argv[:1] != ["fit"] or "--help" in argv or "-h" in argv:
        return False
    rest = argv[1:]
    capture = next((a for i, a in enumerate(rest) if not a.startswith("-") and not (i and rest[i - 1] == "--out")
                    and _is_capture(a)), None)
    if capture is None:
        return False
    from ..io.exr import set_exr_threads
    from ..io.outputs import available_cores
    from ..io.prefetch import start

    threads = next((rest[i + 1] for i, a in enumerate(rest[:-1]) if a == "--threads"), None)
    threads = next((a.split("=", 1)[1] for a in rest if a.startswith("--threads=")), threads)
    n = int(threads) if threads is not None and threads.isdigit() and int(threads) > 0 else available_cores()
    set_exr_threads(n)
    return start(os.fspath(capture))


def _is_capture(arg: str) -> bool:
    from pathlib import Path

    p = Path(arg)
    return (p / "capture.json").is_file() or (p.suffix == ".json" and p.is_file())


def _main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = bool(getattr(args, "debug", False))
    if not hasattr(args, "_run"):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except RoughtorchError as err:
        if debug:
            traceback.print_exc()
        msg = " ".join(str(err).split())
        print(f"roughtorch {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"roughtorch {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # internal error: one line unless --debug
        if debug:
            traceback.print_exc()
        else:
            print(
                f"roughtorch {args.command}: internal error: {type(err).__name__}: {err} (rerun with --debug for a traceback)",
                file=sys.stderr,
            )
        return 1
