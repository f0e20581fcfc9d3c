"""Settings groups: the helpers behind the typed groups of ``Trajectron``
(:mod:`models.trajectron_config`), ``MPFModule`` (:mod:`mpf_train.module_config`) and
``MPFDataModule`` (:mod:`mpf_train.data.datamodule_config`). It lives in ``models/`` (it imports
nothing, so the models can use it without the training framework); the layers above import it.

A group is a dataclass; a constructor takes it as an instance, a mapping of its fields (Hydra
builds the instance from the node's ``_target_``; a plain mapping works too) or ``None`` for its
defaults. ``moved`` maps each former flat name to ``"group.field"``.
"""
from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Mapping

HYDRA_KEYS = ("_target_", "_convert_", "_recursive_", "_partial_")


def moved_keys(groups: Mapping[str, type], renamed: Mapping[str, str] | None = None) -> dict[str, str]:
    """``{former flat name: "group.field"}``: every field under its own name, except those of
    ``renamed`` (``{"dec_hidden": "decoder.hidden"}``)."""
    renamed = dict(renamed or {})
    out = {f.name: f"{g}.{f.name}" for g, cls in groups.items() for f in dataclasses.fields(cls)}
    out = {k: v for k, v in out.items() if v not in renamed.values()}
    return {**out, **renamed}


def hint(key: str, fields: set[str], moved: Mapping[str, str]) -> str:
    """Where a former name went, else the closest fields, else the list of them."""
    if key in moved:
        return f"moved to {moved[key]}"
    close = difflib.get_close_matches(key, sorted(fields), n=3, cutoff=0.6)
    if close:
        return "did you mean " + " or ".join(repr(c) for c in close) + "?"
    return "its fields are " + ", ".join(sorted(fields))


def as_group(value: Any, name: str, groups: Mapping[str, type], owner: str, moved: Mapping[str, str]) -> Any:
    """The group ``name`` of ``owner`` (a class name, for the messages) from ``value``; an
    unknown key of a mapping is a ``TypeError`` naming it (and, for a former flat name, its new
    place)."""
    cls = groups[name]
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping) or hasattr(value, "items"):
        fields = {f.name for f in dataclasses.fields(cls)}
        items = {str(k): v for k, v in value.items() if k not in HYDRA_KEYS}
        for key in items:
            if key not in fields:
                raise TypeError(f"{owner}: unknown key {key!r} in group {name!r} ({cls.__name__}): {hint(key, fields, moved)}")
        return cls(**items)
    raise TypeError(f"{owner}: group {name!r} must be a {cls.__name__}, a mapping or None, got {type(value).__name__}")


def flat_settings(groups: Mapping[str, type], **values: Any) -> dict[str, Any]:
    """Every field of the group instances ``values`` (by group name) under its own name."""
    out: dict[str, Any] = {}
    for name, group in values.items():
        out.update({f.name: getattr(group, f.name) for f in dataclasses.fields(groups[name])})
    return out


def groups_from_flat(flat: Mapping[str, Any], groups: Mapping[str, type], moved: Mapping[str, str]) -> dict[str, Any]:
    """``{group: instance}`` from former flat settings (by :func:`moved_keys`), the other keys
    passed through unchanged."""
    grouped: dict[str, dict[str, Any]] = {name: {} for name in groups}
    out: dict[str, Any] = {}
    for key, value in flat.items():
        if key in moved:
            group, field = moved[key].split(".")
            grouped[group][field] = value
        else:
            out[key] = value
    out.update({name: groups[name](**values) for name, values in grouped.items()})
    return out


__all__ = ["HYDRA_KEYS", "moved_keys", "hint", "as_group", "flat_settings", "groups_from_flat"]
