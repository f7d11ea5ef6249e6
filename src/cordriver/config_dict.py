"""Mappings (JSON, YAML, checkpoint hyper-parameters) into frozen config dataclasses, merged deeply.

Every config's ``from_dict`` goes through :func:`merge_config`: the mapping is laid over a
base config (a named preset or the defaults) field by field, and a mapping given for a field
that holds a nested config (``TrainConfig.corridor``, ``Stage2Config.qp``,
``CorridorQPConfig.vehicle``, ``PlannerConfig.corridor``, ...) is laid over that nested config
of the base in the same way, so an override changes only the keys it names::

    TrainConfig.from_dict({"preset": "M1", "corridor": {"cor_weight": 2.0}})
    # M1's corridor weights (L_map, L_agent, L_area off) with L_cor at 2.0

A shallow merge would replace the whole nested config by the defaults plus the named keys.

Values are normalised so that ``from_dict(c.to_dict()) == c`` and ``to_dict`` gives the same
JSON again, also after a JSON round trip: a list given for a tuple field becomes a tuple, an
``int`` given for a ``float`` field becomes a ``float`` (so ``1`` and ``1.0`` give one config
and one config hash).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, TypeVar

from cordriver.errors import InputError

C = TypeVar("C")

PRESET_KEY = "preset"


def _normalise(value: Any, like: Any) -> Any:
    """``value`` in the type of the base value ``like`` where JSON loses it (tuples, floats)."""
    if isinstance(like, tuple) and isinstance(value, list | tuple):
        if len(value) == len(like):
            return tuple(_normalise(v, w) for v, w in zip(value, like, strict=True))
        return tuple(value)
    if isinstance(like, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def merge_config(
    base: C,
    overrides: Mapping[str, Any],
    *,
    presets: Mapping[str, Any] | None = None,
    field_presets: Mapping[str, Mapping[str, Any]] | None = None,
) -> C:
    """``base`` with the keys of ``overrides`` laid over it, nested configs merged the same way.

    Args:
        base: a frozen config dataclass instance (a preset or the defaults).
        overrides: field name -> value. A ``"preset"`` key (when ``presets`` is given) replaces
            ``base`` by that preset first. A mapping for a field whose base value is a config
            dataclass is merged into that value (recursively); a config instance replaces it.
        presets: the named presets of ``type(base)`` (``None``: a ``"preset"`` key is unknown).
        field_presets: per nested field, the presets a ``"preset"`` key inside that field's
            mapping may name (e.g. ``{"qp": {"official": OFFICIAL, "paper": PAPER}}``).

    Returns:
        A new config of ``type(base)``, built by its constructor (so its checks run).

    Raises:
        InputError: ``overrides`` is not a mapping, has keys that are not fields, or names an
            unknown preset (the message names the config class and lists the known names).
    """
    cls = type(base)
    if not isinstance(overrides, Mapping):
        raise InputError(f"{cls.__name__}: expected a mapping of fields, got {type(overrides).__name__}")
    data = dict(overrides)
    if PRESET_KEY in data:
        name = data.pop(PRESET_KEY)
        if presets is None or name not in presets:
            known = sorted(presets) if presets else []
            raise InputError(f"{cls.__name__}: unknown preset {name!r}; known: {known}")
        base = presets[name]
    known = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - known)
    if unknown:
        raise InputError(f"{cls.__name__}: unknown keys {unknown}; known: {sorted(known)}")
    field_presets = field_presets or {}
    changes = {}
    for key, value in data.items():
        current = getattr(base, key)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            changes[key] = merge_config(current, value, presets=field_presets.get(key))
        else:
            changes[key] = _normalise(value, current)
    return dataclasses.replace(base, **changes)


def config_from_dict(
    cls: type[C],
    data: Mapping[str, Any],
    presets: Mapping[str, Any] | None = None,
    *,
    field_presets: Mapping[str, Mapping[str, Any]] | None = None,
) -> C:
    """A ``cls`` from a mapping: :func:`merge_config` over ``cls()`` (or over ``data["preset"]``)."""
    return merge_config(cls(), data, presets=presets, field_presets=field_presets)
