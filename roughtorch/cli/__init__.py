"""The ``roughtorch`` command line (also ``python -m roughtorch``).

Each subcommand lives in its own module ``roughtorch.cli.<name>`` exposing ``add_parser(subparsers)``
(registers its arguments, with ``--help`` text) and ``run(args) -> int``.  Register a new one in
``COMMANDS``.  Exit status: 0 success, 2 bad input (a :class:`~roughtorch.errors.RoughtorchError`, one
line on stderr naming file, field and expectation), 1 internal error; ``--debug`` shows tracebacks.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from collections.abc import Sequence

from ..errors import RoughtorchError

__all__ = ["main", "build_parser", "COMMANDS"]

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
