"""Compiled twins: the few hot functions that a package also builds from Cython source (issue 25).

Each has a pure-Python original beside it, which stays the definition: the twin must give the same
results, bit for bit (tests/test_compiled.py runs both on the same inputs). The package's own build
compiles the twins (setup.py, with gcc and Python's headers); where it could not, or with
``LEGFARM_PURE=1`` in the environment, the originals run. :func:`twins` says which is in use; a
worker names it in its platform (worker/worker.py), which every recorded result keeps.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TypeVar

PURE_ENV = "LEGFARM_PURE"  # set (to anything but 0) to run the pure-Python originals

F = TypeVar("F", bound=Callable[..., object])

_IN_USE: dict[str, str] = {}


def pure_forced() -> bool:
    return os.environ.get(PURE_ENV, "") not in ("", "0")


def twin(name: str, compiled: object, pure: F) -> F:
    """``compiled`` (the extension's function, None where it was not built) unless the pure original
    is forced; ``name`` is what :func:`twins` calls it."""
    if compiled is None or pure_forced():
        _IN_USE[name] = "pure" if compiled is not None else "pure (not built)"
        return pure
    _IN_USE[name] = "compiled"
    return compiled  # type: ignore[return-value]


def twins() -> dict[str, str]:
    """Each twin's name and which runs: "compiled", "pure" (forced) or "pure (not built)"."""
    return dict(_IN_USE)
