"""Export one JSON Schema per message type to ``schemas/jsonschema/`` (``python -m schemas.export``)."""
from __future__ import annotations

import json
from pathlib import Path

import msgspec

from schemas import messages as m

OUT = Path(__file__).parent / "jsonschema"

EXPORTED = [m.Imu, m.Lidar, m.Joints, m.Load, m.GaitEvent, m.TruthLeg, m.TruthTrip, m.EstimateLeg,
            m.PredictHip, m.PlanTrajectory, m.PlanBounds, m.ParamSet, m.ParamState, m.Status]


def schema_for(tp: type) -> dict:
    """A self-contained JSON Schema (definitions inlined under $defs) for one Struct."""
    (ref,), components = msgspec.json.schema_components([tp], ref_template="#/$defs/{name}")
    name = ref["$ref"].rsplit("/", 1)[1]
    root = dict(components.pop(name))
    if components:
        root["$defs"] = components
    root["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    root["title"] = name
    return root


def schema_text(tp: type) -> str:
    return json.dumps(schema_for(tp), indent=2, sort_keys=True) + "\n"


def schema_name(tp: type) -> str:
    return f"swingsafe.{tp.__name__}"


def main() -> None:
    OUT.mkdir(exist_ok=True)
    for tp in EXPORTED:
        (OUT / f"{tp.__name__}.json").write_text(schema_text(tp))
    print(f"wrote {len(EXPORTED)} schemas to {OUT}")


if __name__ == "__main__":
    main()
