"""``roughtorch info CAPTURE_DIR``: validate and summarise a capture without fitting.

Prints the setup, camera, conditions and their polarization, what can be estimated by which method,
and every problem found (each image is decoded to check that it is readable and of the right size).
Exit status 0 when no problem is found, 2 otherwise (the last line on stderr names the first problem).
"""
from __future__ import annotations

import argparse
import os
import sys

from ..errors import CaptureError, RoughtorchError

__all__ = ["add_parser", "run", "summarise"]

_MAX_LISTED = 24


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``info`` subcommand's arguments.

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["cap", "--no-decode"])
        >>> args.capture, args.no_decode
        ('cap', True)
    """
    p = subparsers.add_parser(
        "info",
        help="validate and summarise a capture (no fitting)",
        description="Validate capture.json and its files and summarise the capture: conditions, polarization, "
        "which methods the pattern set supports, and problems found.  Exit 0 when valid, 2 otherwise.",
    )
    p.add_argument("capture", metavar="CAPTURE_DIR", help="folder holding capture.json (or the capture.json file)")
    p.add_argument("--no-decode", action="store_true", help="check the manifest and file presence only")
    return p


def summarise(capture, decode: bool = True) -> tuple[list[str], list[str]]:
    """-> (summary lines, problems) for a validated :class:`~roughtorch.io.capture.Capture`.

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> lines, problems = summarise(load_example_capture())
        >>> print("\\n".join(line for line in lines if line.startswith(("setup", "auto picks"))))
        setup:        continuous
        auto picks:   full (setup 'continuous': the pattern set determines all second moments)
        >>> problems
        []
    """
    from ..io.images import read_image
    from ..pipeline import choose_method, method_support

    lines = [
        f"capture:      {capture.path}",
        f"setup:        {capture.setup}" + (f" (coverage {capture.coverage_deg:g} deg)" if capture.coverage_deg else ""),
        f"camera:       {capture.camera.model} {capture.width}x{capture.height}",
        f"images:       {len(capture.images)}" + (" (one light at a time)" if capture.olat else ""),
    ]
    if capture.lights is not None:
        lines.append(f"lights:       {len(capture.lights)} LEDs from {capture.lights_file}")
    lines.append(f"polarization: {', '.join(capture.polarization_modes)}"
                 + ("" if capture.has_diffuse else " (specular only: no diffuse maps)"))
    lines.append(f"conditions:   {len(capture.conditions)}")
    shown = capture.conditions if len(capture.conditions) <= _MAX_LISTED else capture.conditions[:_MAX_LISTED]
    for c in shown:
        pols = ", ".join(f"{g.key} x{len(g.entries)}" if len(g.entries) > 1 else g.key for g in c.groups)
        lines.append(f"  {c.name:<14} {c.mode:<7} [{pols}]")
    if len(shown) < len(capture.conditions):
        lines.append(f"  ... and {len(capture.conditions) - len(shown)} more")
    if capture.olat:
        lines.append(f"synthesized:  {', '.join(capture.pattern_set.names)}")
    problems: list[str] = []
    lines.append("methods:")
    for m, why in method_support(capture).items():
        lines.append(f"  {m:<10} {'yes' if why is None else 'no: ' + why}")
    try:
        chosen, why = choose_method(capture, "auto")
        lines.append(f"auto picks:   {chosen} ({why})")
    except RoughtorchError as e:
        problems.append(" ".join(str(e).split()))
    if decode:
        saturated = []
        for fld, path in capture.files():
            if fld == "lights":
                continue
            try:
                im = read_image(path, field=fld)
            except RoughtorchError as e:
                problems.append(" ".join(str(e).split()))
                continue
            if (im.height, im.width) != (capture.height, capture.width):
                problems.append(f"{path}: {fld}: image is {im.width}x{im.height}, expected "
                                f"{capture.width}x{capture.height} (camera.width x camera.height)")
            if fld != "mask" and im.saturation is not None and im.saturation.any():
                saturated.append((int(im.saturation.sum()), fld))
        if saturated:
            n, fld = max(saturated)
            lines.append(f"saturation:   {len(saturated)} image(s) have saturated pixels (most: {n} in {fld}); "
                         "they are masked unless another exposure of the same condition covers them")
    for w in capture.warnings:
        lines.append(f"warning:      {w}")
    return lines, problems


def run(args: argparse.Namespace) -> int:
    """``roughtorch info``: print the summary of ``args.capture``; a CaptureError (exit 2) when it has problems.

    Examples:
        >>> from roughtorch.cli import build_parser
        >>> from roughtorch.sim import example_capture
        >>> run(build_parser().parse_args(["info", str(example_capture().parent)]))
        capture:      .../capture.json
        setup:        continuous
        ...
        problems:     none
        0
    """
    from ..io.capture import load_capture

    cap = load_capture(args.capture)
    lines, problems = summarise(cap, decode=not args.no_decode)
    lines.append(f"problems:     {len(problems) or 'none'}")
    lines += [f"  {p}" for p in problems]
    try:
        print("\n".join(lines))
        sys.stdout.flush()
    except BrokenPipeError:  # e.g. piped into head: not an error of the capture (Python docs' recipe)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    if problems:
        raise CaptureError(f"{len(problems)} problem(s) found; first: {problems[0]}")
    return 0
