"""Dataclass parameters built from the registry: each field names its configuration key once.

A parameter dataclass declares its fields with :func:`knob`::

    @dataclass(frozen=True)
    class PlannerParams(Configurable):
        buffer: float = knob("planner.buffer_deg", math.radians)   # eq. 29 θ⁰_buf, rad

The field's default *is* the registry's default for that key (``services/*/params.py``), passed
through the conversion (degrees to radians here), so the two cannot disagree, and
``PlannerParams.from_config(cfg)`` reads every knob from a configuration with the same
conversion.  A field that is not a configuration key (a physical constant, a sample period)
is declared with :func:`fixed` and says why.  ``tests/common/test_knobs.py`` checks every
:class:`Configurable` dataclass: each field is a knob or fixed, and the defaults equal a build from
the registry's defaults.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

from services.common.config import registry

KEY = "config_key"
CONVERT = "config_convert"
FIXED = "fixed_because"


def _plain(kind: type, value: Any) -> Any:
    """A configuration value as a dataclass holds it: lists become tuples of floats."""
    if kind is list:
        return tuple(float(v) for v in value)
    if kind is bool:
        return bool(value)
    return kind(value)


def knob(key: str, convert: Callable[[Any], Any] | None = None) -> Any:
    """A dataclass field bound to registry ``key``; its default is the key's default, converted."""
    p = registry()[key]
    default = _plain(p.kind, p.default)
    if convert is not None:
        default = convert(default)
    return dataclasses.field(default=default, metadata={KEY: key, CONVERT: convert})


def fixed(default: Any, why: str) -> Any:
    """A dataclass field that is deliberately not a configuration key (``why`` says why)."""
    return dataclasses.field(default=default, metadata={FIXED: why})


def values_from_config(cls: type, cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The knobs of dataclass ``cls`` present in ``cfg``, by field name, converted."""
    reg = registry()
    kw = {}
    for f in dataclasses.fields(cls):
        key = f.metadata.get(KEY)
        if key is None or key not in cfg:
            continue
        v = _plain(reg[key].kind, cfg[key])
        conv = f.metadata.get(CONVERT)
        kw[f.name] = conv(v) if conv is not None else v
    return kw


class Configurable:
    """Mixin of parameter dataclasses whose fields are :func:`knob` s (or :func:`fixed`)."""

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]):
        """Build from configuration keys (configuration units); keys absent from ``cfg`` keep their default."""
        return cls(**values_from_config(cls, cfg))
