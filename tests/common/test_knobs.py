"""Parameter dataclasses are built from the registry: each field is a knob (a configuration key) or fixed.

A dataclass default that disagreed with the registry (as ``uncertainty_margin`` once did, dataclass
``auto`` against registry ``off``) fails here: the defaults must equal a build from the registry's
defaults, and every field must name its key (or say why it has none).
"""
import dataclasses
import math

import pytest

from services.common.config import Config, registry
from services.common.knobs import CONVERT, FIXED, KEY, Configurable, knob, values_from_config

# importing the modules defines their parameter classes
import services.acquisition.gait_model  # noqa: F401
import services.acquisition.rig  # noqa: F401
import services.acquisition.sensors  # noqa: F401
import services.acquisition.trip_elicitation  # noqa: F401
import services.common.leg_model  # noqa: F401
import services.estimation.ekf  # noqa: F401
import services.planning.minjerk  # noqa: F401
import services.planning.planner  # noqa: F401
import services.prediction.scheduler  # noqa: F401


def _configured():
    out, todo = [], list(Configurable.__subclasses__())
    while todo:
        c = todo.pop()
        out.append(c)
        todo.extend(c.__subclasses__())
    return sorted(out, key=lambda c: c.__name__)


CLASSES = _configured()


def test_the_parameter_classes_are_found():
    names = {c.__name__ for c in CLASSES}
    assert {"PlannerParams", "MinJerkParams", "EKFParams", "LegParams", "SensorParams", "RigParams",
            "GaitParams", "ElicitationParams", "SchedulerParams"} <= names


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_field_is_a_knob_or_says_why_not(cls):
    reg = registry()
    for f in dataclasses.fields(cls):
        if FIXED in f.metadata:
            assert f.metadata[FIXED], f"{cls.__name__}.{f.name}: fixed without a reason"
            continue
        assert KEY in f.metadata, f"{cls.__name__}.{f.name} has no configuration key (use knob() or fixed())"
        assert f.metadata[KEY] in reg, f"{cls.__name__}.{f.name}: unknown key {f.metadata[KEY]}"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_defaults_are_the_registry_defaults(cls):
    reg = registry()
    d = cls()
    assert cls.from_config(Config()) == d
    for f in dataclasses.fields(cls):
        key = f.metadata.get(KEY)
        if key is None:
            continue
        p = reg[key]
        want = tuple(p.default) if isinstance(p.default, list) else p.default
        conv = f.metadata.get(CONVERT)
        if conv is not None:
            want = conv(want)
        assert getattr(d, f.name) == want, f"{cls.__name__}.{f.name} = {getattr(d, f.name)!r}, registry {key} → {want!r}"


def test_a_field_default_written_by_hand_is_caught():
    @dataclasses.dataclass(frozen=True)
    class Drifted(Configurable):
        buffer: float = dataclasses.field(default=0.1, metadata={KEY: "planner.buffer_deg", CONVERT: math.radians})

    assert Drifted.from_config(Config()) != Drifted()      # what test_defaults_are_the_registry_defaults checks


def test_from_config_converts_units_and_types():
    cfg = Config()
    cfg.set("planner.buffer_deg", 10.0)
    cfg.set("planner.n_samples", 12)
    cfg.set("leg.imu_offset_m", [0.1, 0.0, -0.2])
    cfg.set("planner.sqp_tol_m", 0.004)
    from services.common.leg_model import LegParams
    from services.planning.planner import PlannerParams
    p = PlannerParams.from_config(cfg)
    assert p.buffer == pytest.approx(math.radians(10.0)) and p.n_samples == 12 and isinstance(p.n_samples, int)
    assert p.sqp_tol_m == 0.004
    assert LegParams.from_config(cfg).imu_offset_m == (0.1, 0.0, -0.2)
    # a plain dict with only some keys: the rest keep their defaults
    q = PlannerParams.from_config({"planner.mode": "joint", "planner.trust_region_deg": 20})
    assert q.mode == "joint" and q.trust_region == pytest.approx(math.radians(20.0)) and q.n_samples == 20
    assert values_from_config(PlannerParams, {"not.a.key": 1}) == {}


def test_knob_refuses_an_unknown_key():
    with pytest.raises(KeyError):
        knob("planner.no_such_key")
