"""Run the ``Examples`` of every roughtorch module with ``doctest`` (kornia / colour-science style).

Every module under ``roughtorch`` is imported (``pkgutil.walk_packages``); a module whose import needs an
optional dependency must be listed in ``OPTIONAL`` with that dependency, and is skipped (with the reason shown)
only when the dependency is missing.  Modules without examples are imported and contribute no doctest.
"""
from __future__ import annotations

import ast
import doctest
import importlib
import importlib.util
import pkgutil
from pathlib import Path

import pytest

import roughtorch

# module -> the optional distribution its import needs (nothing else may fail to import)
OPTIONAL: dict[str, str] = {}
# modules that must not be imported here, and why; they may hold no examples (checked on their source)
NOT_IMPORTED: dict[str, str] = {"roughtorch.__main__": "runs the command line when imported"}

MODULES = sorted(m.name for m in pkgutil.walk_packages(roughtorch.__path__, prefix="roughtorch."))

# modules whose public functions must carry examples (each public function has a doctest Example)
MUST_HAVE_EXAMPLES = (
    "roughtorch._checks",
    "roughtorch.brdf.ward",
    "roughtorch.brdf.microfacet",
    "roughtorch.brdf.lambert",
    "roughtorch.brdf.fresnel",
    "roughtorch.brdf.blinn_phong",
    "roughtorch.brdf.ashikhmin_shirley",
    "roughtorch.brdf.registry",
    "roughtorch.patterns",
    "roughtorch.separation",
    "roughtorch.calib.angles",
    "roughtorch.calib.leds",
    "roughtorch.calib.stage",
)


def _import(name: str):
    if name in NOT_IMPORTED:
        source = importlib.util.find_spec(name).loader.get_source(name)
        assert ">>>" not in source, f"{name} has examples but is not imported ({NOT_IMPORTED[name]})"
        return None  # checked on its source: nothing to run
    dep = OPTIONAL.get(name)
    if dep is not None and importlib.util.find_spec(dep) is None:
        pytest.skip(f"{name} needs the optional dependency {dep!r}")
    return importlib.import_module(name)


@pytest.mark.parametrize("name", MODULES)
def test_module_examples(name):
    module = _import(name)
    if module is None:
        return
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    tests = [t for t in finder.find(module, name) if t.examples]
    for t in tests:
        runner.run(t)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed (output above)"


def test_modules_found_and_examples_present():
    assert len(MODULES) > 40 and "roughtorch.calib.highlights" in MODULES
    finder = doctest.DocTestFinder(exclude_empty=True)
    for name in MUST_HAVE_EXAMPLES:
        assert any(t.examples for t in finder.find(importlib.import_module(name), name)), name


# Public functions and classes (top level, no leading underscore) that have no ``Examples`` section yet, and
# why.  Everything else under roughtorch/ must have one (kornia / colour-science style); the test below fails on a new
# public object without an example, and on an entry here that has gained one (so the list stays true).
NO_EXAMPLE_YET: dict[str, str] = {
    # a real run takes far longer than a doctest should (ONNX export: 10-60 s; a Dask cluster: seconds to
    # start); tests/test_onnx_export.py, tests/test_export_pipeline.py, tests/test_batch.py run them
    "roughtorch.export.export_estimator": "ONNX export",
    "roughtorch.export.export_mapping": "ONNX export (~40 s CPU)",
    "roughtorch.export_pipeline.export_pipeline": "ONNX export",
    "roughtorch.uncertainty.export.export_standard_errors": "ONNX export (tests/uncertainty/test_export.py runs it)",
    "roughtorch.cli.export.run": "ONNX export",
    "roughtorch.batch.local_cluster": "starts a Dask cluster",
    "roughtorch.batch.fit_many": "starts a Dask cluster",
    "roughtorch.cli.batch.run": "starts a Dask cluster",
    "roughtorch.cli.demo.demo": "simulates and fits several captures (~8 s)",
    "roughtorch.cli.demo.run": "simulates and fits several captures (~8 s)",
    "roughtorch.cli.lut.run": "builds a table (~12 s even with --grid quick)",
    "roughtorch.cli.validate.run": "needs fitted maps and a photograph; tests/cli/test_cli.py runs it",
    # the simulator-built truncation table (about 5 s per cone angle); tests/test_coverage.py runs them
    "roughtorch.coverage.forward_grid": "integrates 56 x 48 Ward lobes twice with the simulator (seconds)",
    "roughtorch.coverage.build_table": "builds a truncation table (about 5 s)",
    "roughtorch.coverage.get_table": "builds a truncation table on a cold cache (about 5 s)",
}


def _public_without_examples() -> list[str]:
    root = Path(roughtorch.__file__).resolve().parent
    out = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root.parent).with_suffix("")
        mod = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and not node.name.startswith("_"):
                if "Example" not in (ast.get_docstring(node) or ""):
                    out.append(f"{mod}.{node.name}")
    return out


def test_every_public_object_has_an_example():
    missing = _public_without_examples()
    new = [m for m in missing if m not in NO_EXAMPLE_YET]
    assert not new, f"public functions/classes without an Examples section: {new}"
    gained = [m for m in NO_EXAMPLE_YET if m not in missing]
    assert not gained, f"these have examples now: remove them from NO_EXAMPLE_YET: {gained}"
