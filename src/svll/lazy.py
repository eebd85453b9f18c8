"""Names a package exports but imports only on first use (PEP 562), so ``import svll.x`` stays light.

Used by the packages' ``__init__`` modules::

    __getattr__, __dir__ = lazy_exports(__name__, _LAZY, globals(), __all__)
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str, lazy: Mapping[str, str], namespace: MutableMapping[str, Any], exported: Sequence[str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The module-level ``__getattr__`` and ``__dir__`` of ``package``.

    Args:
        package: the package's ``__name__`` (named in the ``AttributeError``).
        lazy: exported name -> the module that defines it, imported on first access.
        namespace: the package's ``globals()``: a loaded name is kept there, so it loads once.
        exported: the package's ``__all__``.
    """

    def __getattr__(name: str) -> Any:
        if name in lazy:
            value = getattr(importlib.import_module(lazy[name]), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exported))

    return __getattr__, __dir__
