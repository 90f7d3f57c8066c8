"""A Python port of the rules of Foxglove's JSON Schema parser, for testing exported schemas.

Ported from ``packages/mcap-support/src/parseJsonSchema.ts`` of foxglove/studio (commit 9abf665) and of
lichtblick-suite/lichtblick (commit d99b475), which differ only in how they map ``integer``
(studio: uint32, Lichtblick: float64).  The rules, not the code, are ported: what the parser accepts and
what it throws on, with the same messages, and the datatypes it derives.  JavaScript behaviours the
parser relies on are kept: a ``switch`` compares with ``===`` (so a type list never matches a case),
``Object.entries(undefined)`` throws (an object without ``properties``), and reading ``.type`` of
missing ``items`` throws.
"""
from __future__ import annotations

import json
from dataclasses import dataclass


class SchemaRejected(Exception):
    """What the parser throws."""


@dataclass(frozen=True)
class Field:
    name: str
    type: str
    is_array: bool = False
    is_complex: bool = False
    is_constant: bool = False
    value: float | None = None


def _js(v) -> str:
    # JSON.stringify(undefined) is undefined, not "null"
    return "undefined" if v is _MISSING else json.dumps(v)


_MISSING = object()


def _is_js_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def parse_json_schema(root: dict, root_type: str, integer: str = "float64") -> dict[str, list[Field]]:
    """Datatypes by type name, or :class:`SchemaRejected` with the parser's message.

    ``integer``: ``"float64"`` (Lichtblick) or ``"uint32"`` (Foxglove Studio)."""
    datatypes: dict[str, list[Field]] = {}

    def add(schema: dict, type_name: str, key_path: list[str]) -> None:
        fields: list[Field] = []
        if schema.get("type", _MISSING) != "object":
            raise SchemaRejected(f'Expected "type": "object" for schema {type_name}, got '
                                 f'{_js(schema.get("type", _MISSING))}')
        props = schema.get("properties", _MISSING)
        if not isinstance(props, dict):
            raise SchemaRejected(f"TypeError: Cannot convert undefined or null to object ({type_name}.properties)")
        for name, fs in props.items():
            path = ".".join(key_path + [name])
            one_of = fs.get("oneOf", _MISSING)
            if isinstance(one_of, list):
                if all(_is_js_number(a.get("const")) for a in one_of):
                    fields.extend(Field(a.get("title"), "uint32", is_constant=True, value=a["const"]) for a in one_of)
                    fields.append(Field(name, "uint32"))
                    continue
                raise SchemaRejected(f"Unsupported type for {path}: oneOf alternatives must have number values")
            t = fs.get("type", _MISSING)
            if t == "boolean":
                fields.append(Field(name, "bool"))
            elif t == "string":
                enc = fs.get("contentEncoding", _MISSING)
                if enc is _MISSING:
                    fields.append(Field(name, "string"))
                elif enc == "base64":
                    fields.append(Field(name, "uint8", is_array=True))
                else:
                    raise SchemaRejected(f"Unsupported contentEncoding {_js(enc)} in {path}")
            elif t == "number":
                fields.append(Field(name, "float64"))
            elif t == "integer":
                fields.append(Field(name, integer))
            elif t == "object":
                nested = f"{type_name}.{name}"
                add(fs, nested, key_path + [name])
                fields.append(Field(name, nested, is_complex=True))
            elif t == "array":
                items = fs.get("items", _MISSING)
                if not isinstance(items, dict):
                    raise SchemaRejected(f"TypeError: Cannot read properties of undefined (reading 'type') at {path}")
                it = items.get("type", _MISSING)
                if it == "boolean":
                    fields.append(Field(name, "bool", is_array=True))
                elif it == "string":
                    if items.get("contentEncoding", _MISSING) is not _MISSING:
                        raise SchemaRejected(f"Unsupported contentEncoding {_js(items['contentEncoding'])} "
                                             f"for array item {path}")
                    fields.append(Field(name, "string", is_array=True))
                elif it == "number":
                    fields.append(Field(name, "float64", is_array=True))
                elif it == "integer":
                    fields.append(Field(name, integer, is_array=True))
                elif it == "object":
                    nested = f"{type_name}.{name}"
                    add(items, nested, key_path + [name])
                    fields.append(Field(name, nested, is_array=True, is_complex=True))
                else:
                    raise SchemaRejected(f"Unsupported type {_js(it)} for array item {path}")
            else:   # "null", a type list, a missing type
                raise SchemaRejected(f"Unsupported type {_js(t)} for {path}")
        datatypes[type_name] = fields

    add(root, root_type, [])
    return datatypes
