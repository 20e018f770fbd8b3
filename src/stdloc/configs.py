"""Serialisation shared by the stage configs (frozen dataclasses saved with every map), and
the on/off switches read from the environment (:func:`env_switch`)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = ["MAP_STAGE_TABLES", "MAP_TABLE_KEYS", "ConfigDict", "check_choice", "check_keys",
           "check_override_types", "check_values", "env_switch", "record_with_defaults",
           "toml_tuples"]

#: The mapping stages whose config fields a mapping-settings table holds as sub-tables.
MAP_STAGE_TABLES = ("gaussians", "landmarks", "detector", "photos")
#: The keys of a mapping-settings table (``stdloc map --set/--config``, a bench recipe's
#: ``[scenes.map]``): a preset, the Gaussian stage's resolution / init / background, and
#: per-stage tables of config fields (:func:`stdloc.mapping.pipeline.map_config_from_table`).
MAP_TABLE_KEYS = ("preset", "longest_edge", "init", "background", "chunks", *MAP_STAGE_TABLES)


class ConfigDict:
    """Mixin for frozen config dataclasses: ``to_dict`` / ``from_dict`` with strict keys.

    Tuples become lists in :meth:`to_dict` (JSON); :meth:`from_dict` rejects unknown keys,
    naming them and the valid ones, so a typo in a saved or hand-written config is an error
    instead of a silently ignored setting.
    """

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON-ready values."""
        def plain(v: Any) -> Any:
            return [plain(x) for x in v] if isinstance(v, (tuple, list)) else v

        return {k: plain(v) for k, v in dataclasses.asdict(self).items()}  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Inverse of :meth:`to_dict`; unknown keys are a ``ValueError``."""
        check_keys(cls, data)
        return cls(**dict(data))


def record_with_defaults(config: ConfigDict, saved: Mapping[str, Any]) -> dict[str, Any]:
    """A config as ``saved`` (a map's or checkpoint's record), the fields it lacks filled
    with the defaults of ``config``'s class: a record older than a field counts it as its
    default, which reproduces what that older version did."""
    return {**type(config)().to_dict(), **saved}


def check_keys(cls: type, data: Mapping[str, Any], what: str | None = None) -> None:
    """Raise ``ValueError`` naming the keys of ``data`` that are not fields of the dataclass
    ``cls``, and the valid ones (``what``: the name in the message, default ``cls``'s)."""
    known = sorted(f.name for f in dataclasses.fields(cls))  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"unknown {what or cls.__name__} keys {unknown}; valid keys: {known}")


def check_values(config: Any, rules: Mapping[str, tuple[bool, str]]) -> None:
    """Raise one ``ValueError`` naming every field of the dataclass instance ``config`` whose
    rule fails, with its value and what was expected: ``rules`` maps a field to ``(ok,
    expected)``, e.g. ``{"num_photos": (self.num_photos >= 1, ">= 1")}``."""
    bad = [f"{name}={getattr(config, name)!r} (expected {expected})"
           for name, (ok, expected) in rules.items() if not ok]
    if bad:
        raise ValueError(f"invalid {type(config).__name__} values: {', '.join(bad)}")


def check_choice(what: str, value: Any, choices: tuple[str, ...]) -> None:
    """Raise ``ValueError`` unless ``value`` is one of ``choices``: ``"{what}: expected 'a'
    or 'b', got 'c'"``."""
    if value not in choices:
        names = " or ".join(repr(c) for c in choices)
        raise ValueError(f"{what}: expected {names}, got {value!r}")


def check_override_types(current: Any, overrides: Mapping[str, Any], what: str) -> None:
    """Raise ``ValueError`` naming an override whose value is not of the type of the field
    it replaces in the dataclass instance ``current`` (ints are accepted for floats, lists
    for tuples; a field that is None now takes any value)."""
    for key, value in overrides.items():
        now = getattr(current, key)
        if now is None or value is None:
            continue
        if isinstance(now, bool):
            ok = isinstance(value, bool)
        elif isinstance(now, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(now, float):
            ok = isinstance(value, int | float) and not isinstance(value, bool)
        elif isinstance(now, tuple | list):
            ok = isinstance(value, tuple | list)
        else:
            ok = isinstance(value, type(now))
        if not ok:
            raise ValueError(f"{what} {key!r}: expected a value like {now!r} "
                             f"({type(now).__name__}), got {value!r}")


def toml_tuples(d: Mapping[str, Any]) -> dict[str, Any]:
    """A TOML table's arrays as tuples (the configs' sequence fields are tuples)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def env_switch(name: str, default: bool = True) -> bool:
    """The on/off switch ``$name``: ``1``/``true``/``on`` or ``0``/``false``/``off`` (any case),
    ``default`` when unset.

    Raises:
        ValueError: another value, naming the variable and what it got.
    """
    value = os.environ.get(name, "1" if default else "0").strip().lower()
    if value not in ("0", "1", "false", "true", "off", "on"):
        raise ValueError(f"${name}: expected 0 or 1, got {value!r}")
    return value in ("1", "true", "on")
