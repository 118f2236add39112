"""Lazy package surfaces: public names imported from their modules on first use (PEP 562).

    _EXPORTS = {"AlignConfig": "monst3r_jax.align.config", ...}
    __all__ = sorted(_EXPORTS)
    __getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)

Importing the package then loads none of the modules behind it (e.g. no JAX for a config class).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

__all__ = ["lazy_exports"]


def lazy_exports(namespace: dict, exports: dict[str, str]) -> tuple[Callable, Callable]:
    """Module ``__getattr__`` and ``__dir__`` for ``namespace`` (the package's ``globals()``): a name of
    ``exports`` (name -> module) is imported once, then cached in the namespace."""

    def __getattr__(name: str):
        if name in exports:
            value = getattr(importlib.import_module(exports[name]), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {namespace['__name__']!r} has no attribute {name!r}")

    def __dir__():
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
