"""Export one JSON Schema per message type to ``schemas/jsonschema/`` (``python -m schemas.export``).

The schemas go into every recording (one per channel), so they are written for the JSON Schema
parser of Foxglove and Lichtblick (``packages/mcap-support/src/parseJsonSchema.ts``), which
understands far less than JSON Schema: every property needs a ``type`` that is one string,
objects need ``properties``, arrays need typed ``items`` that are not arrays themselves, and
``$ref``/``anyOf`` are unknown to it.  msgspec's generated schema is therefore transformed here,
generically, so a Struct added later is handled without touching this file:

* ``$ref`` → the referenced definition, inlined (no ``$defs`` left);
* ``enum`` without ``type`` (a ``Literal``) → typed by its values;
* ``anyOf: [X, {"type": "null"}]`` (an ``Optional``) → X, marked ``"x-nullable": true`` and taken out
  of ``required``: the parser accepts no type list, so the nullability lives in an annotation that
  JSON Schema validators ignore (``nullable_view`` restores it for validating data);
* an object without ``properties`` (a ``dict``) → ``"properties": {}`` (its keys stay free);
* a property the parser cannot type at all (an array of arrays, ``Any``, a union of several
  types) is left out of ``properties`` but stays in ``required``; the schema's ``description``
  names it, and Foxglove still shows the value (it parses the JSON whole).
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import msgspec

from schemas import foxglove as fg
from schemas import messages as m

OUT = Path(__file__).parent / "jsonschema"

_BASE = [m.Imu, m.Lidar, m.Joints, m.Load, m.GaitEvent, m.TruthLeg, m.TruthTrip, m.EstimateLeg,
         m.PredictHip, m.PlanTrajectory, m.PlanBounds, m.ParamSet, m.ParamState, m.Status, m.RecorderState,
         m.RawJson, m.AuditEntry, fg.SceneUpdate, fg.FrameTransforms, fg.Log, fg.VizJoints]


def _exported() -> list[type]:
    # Every type of the topic map is exported, so a type the topic map gains is exported with it.
    from schemas.topics import TOPICS

    out = list(_BASE)
    for t in TOPICS.values():
        if t.type not in out:
            out.append(t.type)
    return out


EXPORTED = _exported()

_PRIMITIVE = {str: "string", bool: "boolean", int: "integer", float: "number"}
NULLABLE = "x-nullable"


def _enum_type(values: list) -> str | None:
    kinds = {_PRIMITIVE.get(type(v)) for v in values}
    if kinds == {"integer", "number"}:
        return "number"
    return kinds.pop() if len(kinds) == 1 and None not in kinds else None


def _fits_parser(s: dict) -> bool:
    """Whether the parser can type a (transformed) property schema."""
    t = s.get("type")
    if t == "array":
        return isinstance(s.get("items"), dict) and s["items"].get("type") in ("boolean", "string", "number",
                                                                               "integer", "object")
    return t in ("boolean", "string", "number", "integer", "object")


def _transform(s: Any, defs: dict, seen: tuple = ()) -> dict:
    if not isinstance(s, dict):
        return s
    if "$ref" in s:
        name = s["$ref"].rsplit("/", 1)[1]
        if name in seen:
            raise ValueError(f"recursive type {name}: cannot be inlined")
        target = dict(defs[name])
        extra = {k: v for k, v in s.items() if k != "$ref"}
        return _transform({**target, **extra}, defs, seen + (name,))
    s = dict(s)
    if "anyOf" in s:
        alts = s.pop("anyOf")
        non_null = [a for a in alts if a.get("type") != "null"]
        if len(non_null) == 1:
            inner = _transform(non_null[0], defs, seen)
            desc = s.get("description", inner.get("description"))
            s = {**inner, **s}
            if desc is not None:
                s["description"] = desc
            if len(non_null) < len(alts):
                s[NULLABLE] = True
        else:   # several types: nothing the parser could type; left to the caller to drop
            s["anyOf"] = [_transform(a, defs, seen) for a in alts]
            return s
    if "enum" in s and "type" not in s:
        t = _enum_type(s["enum"])
        if t is not None:
            s["type"] = t
    if s.get("type") == "object" or "properties" in s:
        s["type"] = "object"
        props = {k: _transform(v, defs, seen) for k, v in s.get("properties", {}).items()}
        untyped = [k for k, v in props.items() if not _fits_parser(v)]
        for k in untyped:
            del props[k]
        s["properties"] = props
        nullable = {k for k, v in props.items() if v.get(NULLABLE)}
        if "required" in s:
            s["required"] = [k for k in s["required"] if k not in nullable]
            if not s["required"]:
                del s["required"]
        if "additionalProperties" in s:
            s["additionalProperties"] = _transform(s["additionalProperties"], defs, seen)
        if untyped:
            note = ("Not typed in properties (Foxglove's JSON Schema parser cannot type them; the values are "
                    "in each message): " + ", ".join(untyped) + ".")
            s["description"] = (s["description"].rstrip() + " " + note) if s.get("description") else note
    if "items" in s:
        s["items"] = _transform(s["items"], defs, seen)
    return s


def schema_for(tp: type) -> dict:
    """A self-contained JSON Schema for one Struct, in the form Foxglove's parser accepts."""
    (ref,), components = msgspec.json.schema_components([tp], ref_template="#/$defs/{name}")
    name = ref["$ref"].rsplit("/", 1)[1]
    root = _transform(components[name], components, (name,))
    root["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    root["title"] = name
    return root


def nullable_view(schema: dict) -> dict:
    """The same schema with every ``x-nullable`` property also accepting null: what the data holds."""
    s = copy.deepcopy(schema)

    def walk(node):
        if isinstance(node, dict):
            if node.get(NULLABLE) and isinstance(node.get("type"), str):
                node["type"] = [node["type"], "null"]
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(s)
    return s


def schema_text(tp: type) -> str:
    return json.dumps(schema_for(tp), indent=2, sort_keys=True) + "\n"


def schema_name(tp: type) -> str:
    """``swingsafe.<Type>``, or the Foxglove name of a Foxglove message type (``foxglove.SceneUpdate``)."""
    return getattr(tp, "__schema_name__", None) or f"swingsafe.{tp.__name__}"


def file_name(tp: type) -> str:
    return f"{schema_name(tp).removeprefix('swingsafe.')}.json"


def main() -> None:
    OUT.mkdir(exist_ok=True)
    for tp in EXPORTED:
        (OUT / file_name(tp)).write_text(schema_text(tp))
    print(f"wrote {len(EXPORTED)} schemas to {OUT}")


if __name__ == "__main__":
    main()
