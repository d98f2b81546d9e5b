"""JSON Schema of every wire message, derived from its dataclass (the one schema module).

A recording (``swervenav record``) stores each message as the JSON of its wire map
(``v``, ``type`` and the fields) under the schema :func:`json_schema` gives, so MCAP
tools and Foxglove can name and plot every field without knowing swervenav:

    {"title": "swervenav.Odom", "type": "object",
     "properties": {"v": {"const": 2}, "type": {"const": "odom"}, "x": {"type": "number"}, ...},
     "required": [...], "additionalProperties": false}

Ranges (``spec(lo, hi, length=...)``) become ``minimum``/``maximum``/``minItems``; the
schema describes what :func:`services.common.msgs.decode` accepts, not more.
"""

from __future__ import annotations

import dataclasses
import typing
from functools import lru_cache
from typing import Any, Literal, Union

from services.common.msgs.wire import SCHEMA_VERSION, Message, _hints

SCHEMA_PREFIX = "swervenav."  # a message's schema name: swervenav.<ClassName>


def schema_name(cls: type[Message]) -> str:
    """The schema's name in a recording, e.g. ``swervenav.Odom``."""
    return SCHEMA_PREFIX + cls.__name__


def _bounds(meta: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if meta.get("lo") is not None:
        out["minimum"] = meta["lo"]
    if meta.get("hi") is not None:
        out["maximum"] = meta["hi"]
    return out


def _type_schema(tp: Any, meta: dict[str, Any]) -> dict[str, Any]:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer", **_bounds(meta)}
    if tp is float:
        return {"type": "number", **_bounds(meta)}
    if tp is str:
        return {"type": "string"}
    if origin is Literal:
        return {"type": "string", "enum": list(args)}
    if origin is Union:
        return {"anyOf": [_type_schema(a, {}) for a in args]}
    if origin is tuple:  # tuple[X, ...] (a list) or tuple[X, Y] (a fixed row)
        if len(args) == 2 and args[1] is Ellipsis:
            out: dict[str, Any] = {"type": "array", "items": _type_schema(args[0], meta)}
            if meta.get("length") is not None:
                out["minItems"] = out["maxItems"] = meta["length"]
            if meta.get("max_len") is not None:
                out["maxItems"] = meta["max_len"]
            return out
        return {"type": "array", "prefixItems": [_type_schema(a, {}) for a in args],
                "minItems": len(args), "maxItems": len(args)}
    if origin is dict:
        out = {"type": "object", "additionalProperties": _type_schema(args[1], meta)}
        if meta.get("keys"):
            out["properties"] = {k: _type_schema(args[1], meta) for k in meta["keys"]}
            out["required"] = list(meta["keys"])
        return out
    raise TypeError(f"no JSON Schema for field type {tp!r}")  # a schema bug: a new field type


@lru_cache(maxsize=None)
def _schema(cls: type[Message]) -> dict[str, Any]:
    hints = _hints(cls)
    props: dict[str, Any] = {"v": {"const": SCHEMA_VERSION}, "type": {"const": cls.TYPE}}
    required = ["v", "type"]
    for f in dataclasses.fields(cls):
        props[f.name] = _type_schema(hints[f.name], dict(f.metadata))
        if not f.metadata.get("optional"):
            required.append(f.name)
    doc = (cls.__doc__ or "").strip().split("\n\n")[0]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": schema_name(cls),
            "description": " ".join(doc.split()), "type": "object", "properties": props, "required": required,
            "additionalProperties": False}


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of message class ``cls``'s wire map (a fresh copy)."""
    import copy

    return copy.deepcopy(_schema(cls))
