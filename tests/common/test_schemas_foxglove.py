"""Every exported JSON Schema opens in Foxglove and Lichtblick, and is valid JSON Schema (issue 15).

The Foxglove rules come from a port of ``packages/mcap-support/src/parseJsonSchema.ts``
(``tests/common/foxglove_parser.py``); the JSON Schema rules from the ``jsonschema`` package's
2020-12 meta-schema.
"""
from __future__ import annotations

import json

import jsonschema
import msgspec
import pytest

from schemas import foxglove as fg
from schemas import messages as m
from schemas import topics
from schemas.export import EXPORTED, NULLABLE, file_name, nullable_view, schema_for, schema_name
from tests.common.foxglove_parser import SchemaRejected, parse_json_schema


def _walk(node, path="$"):
    """Every (path, property schema) under ``properties`` and ``items``, recursively."""
    for k, v in node.get("properties", {}).items():
        yield f"{path}.{k}", v
        yield from _walk(v, f"{path}.{k}")
    if isinstance(node.get("items"), dict):
        yield f"{path}[]", node["items"]
        yield from _walk(node["items"], f"{path}[]")


@pytest.mark.parametrize("integer", ["float64", "uint32"], ids=["lichtblick", "foxglove-studio"])
@pytest.mark.parametrize("tp", EXPORTED, ids=schema_name)
def test_foxglove_parser_accepts_every_schema(tp, integer):
    s = schema_for(tp)
    types = parse_json_schema(s, schema_name(tp), integer=integer)
    fields = {f.name for f in types[schema_name(tp)]}
    assert fields == set(s["properties"])
    # nested Structs come out as nested datatypes, not dropped
    if tp is m.PlanTrajectory:
        assert {f.name for f in types["swingsafe.PlanTrajectory.knee"]} == {"knots_s"}
    if tp is fg.SceneUpdate:
        assert "foxglove.SceneUpdate.entities.lines.points" in types


@pytest.mark.parametrize("tp", EXPORTED, ids=schema_name)
def test_schema_shape_every_property_typed_no_ref_no_anyof(tp):
    s = schema_for(tp)
    text = json.dumps(s)
    assert "$ref" not in text and "anyOf" not in text and "$defs" not in text and "oneOf" not in text
    for path, p in _walk(s):
        assert isinstance(p.get("type"), str), f"{path}: untyped or a type list: {p}"
        if "enum" in p:
            assert p["type"] == "string" and all(isinstance(v, str) for v in p["enum"]), path
        if p["type"] == "object":
            assert isinstance(p.get("properties"), dict), path


@pytest.mark.parametrize("tp", EXPORTED, ids=schema_name)
def test_schema_is_valid_json_schema(tp):
    s = schema_for(tp)
    jsonschema.Draft202012Validator.check_schema(s)
    jsonschema.Draft202012Validator.check_schema(nullable_view(s))


def test_the_port_rejects_what_foxglove_rejects():
    """The port has teeth: msgspec's own schemas fail it the way the issue saw them fail."""
    (ref,), comps = msgspec.json.schema_components([m.TruthLeg], ref_template="#/$defs/{name}")
    with pytest.raises(SchemaRejected, match=r"Unsupported type undefined for (phase|controller)"):
        parse_json_schema(comps["TruthLeg"], "x")
    (ref,), comps = msgspec.json.schema_components([m.Status], ref_template="#/$defs/{name}")
    with pytest.raises(SchemaRejected, match=r"Unsupported type undefined for t"):
        parse_json_schema(comps["Status"], "x")
    with pytest.raises(SchemaRejected, match=r'Unsupported type \["number", "null"\] for t'):
        parse_json_schema({"type": "object", "properties": {"t": {"type": ["number", "null"]}}}, "x")
    with pytest.raises(SchemaRejected, match=r'Unsupported type "array" for array item c'):
        parse_json_schema({"type": "object", "properties": {"c": {"type": "array", "items": {
            "type": "array", "items": {"type": "number"}}}}}, "x")
    with pytest.raises(SchemaRejected, match="Cannot convert undefined"):
        parse_json_schema({"type": "object", "properties": {"d": {"type": "object"}}}, "x")
    with pytest.raises(SchemaRejected, match="oneOf alternatives must have number values"):
        parse_json_schema({"type": "object", "properties": {"k": {"oneOf": [{"const": "a"}]}}}, "x")
    types = parse_json_schema({"type": "object", "properties": {"k": {"oneOf": [
        {"title": "A", "const": 0}, {"title": "B", "const": 1}]}}}, "x")
    assert [f.name for f in types["x"]] == ["A", "B", "k"] and types["x"][0].is_constant


def test_nullable_fields_are_marked_and_accept_null_in_the_nullable_view():
    s = schema_for(m.Status)
    assert s["properties"]["t"]["type"] == "number" and s["properties"]["t"][NULLABLE]
    assert "t" not in s["required"]
    st = json.loads(msgspec.json.encode(m.Status(service="x", t=None, wall_time=0.0, rate_hz=0.0,
                                                  lateness_ms=0.0, drops=0)))
    jsonschema.validate(st, nullable_view(s))
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**st, "t": "late"}, nullable_view(s))


def test_untyped_properties_stay_required_and_are_named():
    s = schema_for(m.PlanTrajectory)
    knee = s["properties"]["knee"]
    assert "coeffs" not in knee["properties"] and "coeffs" in knee["required"]
    assert "coeffs" in knee["description"]
    b = schema_for(m.PlanBounds)["properties"]["knee"]
    assert b["properties"]["toe_lower"]["items"] == {"type": "number", NULLABLE: True}
    assert {"region_lower", "region_upper"} <= set(b["required"]) - set(b["properties"])


def _example(t, null: bool):
    """A value of msgspec type info ``t``: every optional is None when ``null`` (else its inner type),
    every list holds min_length items (at least 2)."""
    import msgspec.inspect as mi

    if isinstance(t, mi.Metadata):      # Annotated[..., Meta(...)]
        return _example(t.type, null)
    if isinstance(t, mi.UnionType):
        if null and t.includes_none:
            return None
        return _example(next(x for x in t.types if not isinstance(x, mi.NoneType)), null)
    if isinstance(t, mi.StructType):
        return t.cls(**{f.name: _example(f.type, null) for f in t.fields})
    if isinstance(t, (mi.ListType, mi.TupleType, mi.VarTupleType)):
        n = max(2, getattr(t, "min_length", None) or 0)
        return [_example(t.item_type, null) for _ in range(n)]
    if isinstance(t, mi.DictType):
        return {"k": _example(t.value_type, null)}
    if isinstance(t, mi.LiteralType):
        return t.values[-1]
    simple = {mi.FloatType: 0.5, mi.IntType: 1, mi.StrType: "s", mi.BoolType: True, mi.AnyType: {"any": [1, "x"]}}
    for k, v in simple.items():
        if isinstance(t, k):
            return v
    raise AssertionError(f"no example for {t}")


@pytest.mark.parametrize("null", [False, True], ids=["values", "nulls"])
@pytest.mark.parametrize("tp", EXPORTED, ids=schema_name)
def test_a_message_of_each_type_validates(tp, null):
    """The schema describes the data: a message of each type, with every optional filled or null, as
    encoded on the wire, validates against it (nullable view); a wrong-typed field does not."""
    import msgspec.inspect as mi

    msg = _example(mi.type_info(tp), null)
    data = json.loads(msgspec.json.encode(msg))
    schema = nullable_view(schema_for(tp))
    jsonschema.validate(data, schema)
    typed = [k for k, v in schema["properties"].items() if v.get("type") in ("number", "string", "boolean")]
    if typed:
        k = typed[0]
        bad = {**data, k: [] }
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema)


def test_every_topic_type_is_exported_with_a_file():
    from schemas.export import OUT

    for name, t in topics.TOPICS.items():
        assert t.type in EXPORTED, name
        assert (OUT / file_name(t.type)).exists(), name
    assert file_name(fg.SceneUpdate) == "foxglove.SceneUpdate.json"
