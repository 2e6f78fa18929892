"""Names whose home is another module: a module-level `__getattr__` that says where they live.

It raises an ImportError naming the new home, since `from ... import` turns an AttributeError
into a bare "cannot import name".
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

__all__ = ["moved"]


def moved(module: str, homes: Mapping[str, str]) -> Callable[[str], object]:
    """The `__getattr__` for `module`, whose names in `homes` live in the modules given."""

    def __getattr__(name: str):
        if name in homes:
            raise ImportError(f"{module}.{name} is {homes[name]}.{name}", name=module)
        raise AttributeError(f"module {module!r} has no attribute {name!r}")

    return __getattr__
