"""Run the ``Examples`` of every roughtorch module with ``doctest`` (kornia / colour-science style).

Every module under ``roughtorch`` is imported (``pkgutil.walk_packages``); a module whose import needs an
optional dependency must be listed in ``OPTIONAL`` with that dependency, and is skipped (with the reason shown)
only when the dependency is missing.  Modules without examples are imported and contribute no doctest.
"""
from __future__ import annotations

import doctest
import importlib
import importlib.util
import pkgutil

import pytest

import roughtorch

# module -> the optional distribution its import needs (nothing else may fail to import)
OPTIONAL: dict[str, str] = {}
# modules that must not be imported here, and why; they may hold no examples (checked on their source)
NOT_IMPORTED: dict[str, str] = {"roughtorch.__main__": "runs the command line when imported"}

MODULES = sorted(m.name for m in pkgutil.walk_packages(roughtorch.__path__, prefix="roughtorch."))

# modules whose public functions must carry examples (issue: a doctest Example for each public function)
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
