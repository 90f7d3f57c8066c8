"""Typed messages: exported JSON Schemas stay in sync with the Structs; every topic has a type."""
import json

import msgspec
import pytest

from schemas import messages as m
from schemas import topics
from schemas.export import EXPORTED, OUT, file_name, schema_text


@pytest.mark.parametrize("tp", EXPORTED, ids=lambda t: t.__name__)
def test_exported_schema_in_sync(tp):
    f = OUT / file_name(tp)
    assert f.exists(), f"run `make schemas`: {f.name} missing"
    assert f.read_text() == schema_text(tp), f"run `make schemas`: {f.name} is out of date"


def test_every_topic_has_an_exported_type_with_units():
    for name, t in topics.TOPICS.items():
        assert t.type in EXPORTED
        schema = json.loads((OUT / file_name(t.type)).read_text())
        assert "t" in schema["properties"], name
        assert "description" in schema["properties"]["t"]


def test_keys_and_split():
    assert topics.key("sim0", "sensors/imu") == "swingsafe/sim0/sensors/imu"
    assert topics.split_key("swingsafe/sim1/plan/trajectory") == ("sim1", "plan/trajectory")
    assert topics.type_for("status/planning") is m.Status
    assert topics.type_for("params/planning/set") is m.ParamSet
    with pytest.raises(ValueError):
        topics.key("a/b", "x")


def test_json_round_trip_and_validation():
    msg = m.Imu(t=1.0, gyro=[0.0, 0.1, 0.2], accel=[0.0, 0.0, 9.81])
    data = msgspec.json.encode(msg)
    assert msgspec.json.decode(data, type=m.Imu) == msg
    with pytest.raises(msgspec.ValidationError):
        msgspec.json.decode(b'{"t": 1.0, "gyro": [0, 1], "accel": [0, 0, 9.8]}', type=m.Imu)


def test_no_stale_schema_files():
    """A file in schemas/jsonschema/ whose type is no longer exported is left over (run `make schemas`
    and delete it): recordings would not carry it, and readers of the folder would be misled."""
    from schemas.export import file_name

    assert {p.name for p in OUT.glob("*.json")} == {file_name(t) for t in EXPORTED}
