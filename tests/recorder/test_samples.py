"""The sample sessions of recordings/samples/ (made by recordings/make_samples.py): they open with the
plain ``mcap`` reader, every channel's schema passes the Foxglove-parser port and describes the data,
``analyze`` runs on them, and the Foxglove layout names only channels and fields they have (issue 15)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from schemas.export import nullable_view
from tests.common.foxglove_parser import parse_json_schema

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "recordings" / "samples"
AB, WALK = SAMPLES / "ab_trips_20s.mcap", SAMPLES / "walking_10s.mcap"
LAYOUT = ROOT / "recordings" / "foxglove_layout.json"


@pytest.mark.parametrize("path", [AB, WALK], ids=lambda p: p.name)
def test_opens_with_the_plain_mcap_reader_and_schemas_fit_foxglove(path):
    assert path.stat().st_size < 16e6
    seen: dict[str, int] = {}
    checked: set[str] = set()
    with open(path, "rb") as fh:
        r = make_reader(fh)
        s = r.get_summary()
        validators = {}
        for sc in s.schemas.values():
            assert sc.encoding == "jsonschema"
            schema = json.loads(sc.data)
            parse_json_schema(schema, sc.name)
            validators[sc.id] = jsonschema.Draft202012Validator(nullable_view(schema))
        for schema, ch, msg in r.iter_messages(log_time_order=True):
            assert schema is not None and ch.message_encoding == "json", ch.topic
            seen[ch.topic] = seen.get(ch.topic, 0) + 1
            if seen[ch.topic] <= 3 or seen[ch.topic] % 97 == 0:     # the first and a spread of the rest
                validators[schema.id].validate(json.loads(msg.data))
                checked.add(ch.topic)
    assert sum(seen.values()) == s.statistics.message_count
    assert checked == set(seen)
    for name in ("sensors/batch", "truth/batch", "gait/events", "viz/leg", "viz/tf", "viz/log", "viz/joints"):
        assert seen.get(f"swingsafe/sim0/{name}", 0) > 0, name


def _analyze(path):
    r = subprocess.run([sys.executable, "-m", "services.cli", "analyze", str(path), "--json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_ab_sample_analyses_with_trips_and_both_controllers():
    doc = _analyze(AB)
    assert doc["minjerk"]["swings"] > 0 and doc["reactive"]["swings"] > 0
    assert doc["minjerk"]["trips"] + doc["reactive"]["trips"] >= 1
    assert doc["estimation"]["heel_toe_rmse_mm"] is not None and doc["estimation"]["heel_toe_rmse_mm"] < 100
    meta = __import__("services.common.mcap_io", fromlist=["x"]).read_metadata(AB)
    assert meta["swingsafe.simulate"]["controller"] == "ab" and meta["swingsafe.simulate"]["trip_elicitation"] == "true"
    assert meta["sample"]["made_by"] == "recordings/make_samples.py"


def test_walking_sample_analyses_without_trips():
    doc = _analyze(WALK)
    assert doc["minjerk"]["swings"] >= 5 and doc["minjerk"]["trips"] == 0 and doc["reactive"]["swings"] == 0


def test_layout_names_channels_and_fields_the_sample_has():
    """Every message path of the layout points at a channel of the ab sample and a property of its schema."""
    layout = json.loads(LAYOUT.read_text())
    with open(AB, "rb") as fh:
        s = make_reader(fh).get_summary()
    schemas = {c.topic: json.loads(s.schemas[c.schema_id].data) for c in s.channels.values()}
    text = json.dumps(layout)
    paths = re.findall(r'\\"(swingsafe/[^"\\]+)\\"\.([A-Za-z_]+)', text)
    assert len(paths) >= 8
    for topic, fld in paths:
        assert topic in schemas, topic
        assert fld in schemas[topic]["properties"], (topic, fld)
    panels = layout["configById"]
    assert panels["3D!leg"]["followTf"] == "hip" and "swingsafe/sim0/viz/leg" in panels["3D!leg"]["topics"]
    assert panels["Log!events"]["topicToRender"] in schemas

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
