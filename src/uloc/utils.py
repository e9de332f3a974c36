"""Small helpers shared across tasks."""

from __future__ import annotations

import importlib
import math
import numbers
import os
import types
import typing

import numpy as np

from uloc.errors import ULocError

if typing.TYPE_CHECKING:
    from torch import nn

#: module prefixes a checkpoint's network ``_target_`` may name; extend with
#: ULOC_TRUSTED_TARGETS="pkg1.,pkg2." for your own model packages.
TRUSTED_PREFIXES = ("uloc.",)


def trusted_prefixes() -> tuple[str, ...]:
    extra = tuple(p.strip() for p in os.environ.get("ULOC_TRUSTED_TARGETS", "").split(",") if p.strip())
    return TRUSTED_PREFIXES + extra


def build_network(cfg: dict, **dims) -> nn.Module:
    """Instantiate a network from a plain ``{"_target_": ..., **kwargs}`` dict.

    Only classes under a trusted prefix that are ``nn.Module`` subclasses are built, so a
    config stored in a checkpoint cannot make loading call an arbitrary function.
    """
    from torch import (
        nn,  # here, so that torch-free callers (GO's workers) import this module without it
    )

    cfg = dict(cfg)
    target = cfg.pop("_target_", None)
    if not isinstance(target, str) or not target.startswith(trusted_prefixes()):
        raise ULocError(f"model.net._target_ {target!r} is not a trusted network class "
                        f"(allowed prefixes: {', '.join(trusted_prefixes())}; extend with ULOC_TRUSTED_TARGETS)")
    module_name, _, cls_name = target.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module_name), cls_name)
    except (ImportError, AttributeError) as exc:
        raise ULocError(f"model.net._target_ {target!r} cannot be imported: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise ULocError(f"model.net._target_ {target!r} is not an nn.Module class")
    try:
        return cls(**cfg, **dims)
    except TypeError as exc:
        raise ULocError(f"model.net ({target}): {exc}") from None


_SIMPLE = (int, float, bool, str, type(None))


def _simple_types(annotation) -> tuple[type, ...] | None:
    """The simple types an annotation allows, or None when it is not only simple types."""
    if annotation in _SIMPLE:
        return (annotation,)
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        out = []
        for arg in typing.get_args(annotation):
            sub = _simple_types(arg)
            if sub is None:
                return None
            out.extend(sub)
        return tuple(out)
    if origin is typing.Literal:
        return None
    return None


def check_option_types(target, options: dict, prefix: str) -> None:
    """Reject an option whose value does not match the annotation of ``target``'s constructor
    (plain int/float/bool/str/None annotations only; others are left to the constructor)."""
    try:
        hints = typing.get_type_hints(target.__init__)
    except Exception:  # unresolvable annotations: nothing to check against
        return
    for key, value in options.items():
        if key.startswith("_") or key not in hints:
            continue
        allowed = _simple_types(hints[key])
        if allowed is None:
            continue
        ok = isinstance(value, allowed) and not (isinstance(value, bool) and bool not in allowed)
        if not ok and float in allowed and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            names = "|".join(t.__name__ if t is not type(None) else "null" for t in allowed)
            raise ULocError(f"{prefix}.{key}={value!r}: expected {names}, got {type(value).__name__}")


def positive(value, key: str, what: str, optional: bool = False, error: type[ULocError] = ULocError) -> float | None:
    """``value`` as a finite real number > 0 (Python's or numpy's ints and floats, not a bool),
    or a one-line ``<key>=<value>: <what>`` error (of type ``error``); None passes through when
    ``optional``."""
    if value is None and optional:
        return None
    real = isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)
    if not (real and math.isfinite(value) and value > 0):
        raise error(f"{key}={value}: {what}")
    return float(value)
