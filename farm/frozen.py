"""A cheaper ``__init__`` for the frozen dataclasses made once or more per result.

A frozen dataclass's generated ``__init__`` sets each field through ``object.__setattr__`` (its own
``__setattr__`` refuses), and a coordinator builds several of them a result (requests, profiles,
wire tasks and results, events, genomes). :func:`direct_init` gives such a class an ``__init__`` with
the same signature that writes the instance's ``__dict__`` directly, in less than half the time for
seven fields (`python benchmarks/checks.py`); the instances stay frozen (assignment still raises
``FrozenInstanceError``), compare and hash as before.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def direct_init(cls: type[T]) -> type[T]:
    """Replace the frozen dataclass ``cls``'s ``__init__`` by one that fills ``__dict__`` directly.

    Only for the plain case (every field in ``__init__``, no default factory, no ``InitVar``, no
    slots); anything else raises ``TypeError`` at import, not a wrong object later."""
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen or "__slots__" in cls.__dict__:
        raise TypeError(f"{cls.__name__}: direct_init is for frozen dataclasses without slots")
    env: dict[str, Any] = {}
    args: list[str] = []
    lines: list[str] = []
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if not f.init or f.kw_only or f.default_factory is not dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: direct_init takes plain positional fields only")
        if f.default is dataclasses.MISSING:
            args.append(f.name)
        else:
            env[f"_default_{f.name}"] = f.default
            args.append(f"{f.name}=_default_{f.name}")
        lines.append(f"    fields[{f.name!r}] = {f.name}")
    if hasattr(cls, "__post_init__"):
        lines.append("    self.__post_init__()")
    source = f"def __init__(self, {', '.join(args)}):\n    fields = self.__dict__\n" + "\n".join(lines) + "\n"
    exec(source, env)  # our own field names, as dataclasses itself does
    init = env["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__module__ = cls.__module__
    cls.__init__ = init  # type: ignore[method-assign]
    return cls
