"""Lazy package attributes (PEP 562): a name loads its module on first use (no torch at package import)."""
from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping

__all__ = ["lazy_attributes"]


def lazy_attributes(package: str, names: Mapping[str, str], submodules: Iterable[str] = ()
                    ) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: ``names`` maps an attribute to the submodule defining it,
    ``submodules`` are attributes that are submodules themselves.  A loaded value is cached in the
    package's namespace, so the hook runs once per name.

    Example:
        >>> getattr_, dir_ = lazy_attributes("json", {"JSONDecoder": "decoder"})
        >>> getattr_("JSONDecoder").__name__
        'JSONDecoder'
    """
    subs = tuple(submodules)
    module = importlib.import_module(package)

    def __getattr__(name: str):
        if name in names:
            value = getattr(importlib.import_module(f".{names[name]}", package), name)
        elif name in subs:
            value = importlib.import_module(f".{name}", package)
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        setattr(module, name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(module)) | set(names) | set(subs))

    return __getattr__, __dir__
