"""The leg's deployment: its TOML, its systemd unit, and what `up --source osl` plans (no processes)."""
from __future__ import annotations

import configparser
import shlex
import sys

import pytest

from services import cli
from services.common.config import Config
from services.common.errors import UserError
from services.lab.plan import LabPlan
from tests.conftest import ROOT

LEG_TOML = ROOT / "deploy" / "leg.example.toml"
UNIT = ROOT / "deploy" / "swingsafe-leg.service"


def test_the_example_leg_toml_is_a_valid_configuration():
    cfg = Config.load(LEG_TOML, [])
    assert cfg["acquisition.source"] == "osl" and cfg["lab.join"] and cfg["lab.services"] == "acquisition"
    assert cfg["osl.offline"] is False


def test_the_leg_unit_runs_up_with_the_osl_source_from_the_legs_environment():
    c = configparser.ConfigParser(strict=True, interpolation=None, delimiters=("=",))
    c.optionxform = str
    c.read_string(UNIT.read_text())
    svc = c["Service"]
    assert svc["Type"] == "notify" and svc["KillMode"] == "mixed" and "2" in svc["RestartPreventExitStatus"].split()
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].endswith("/.venv-osl/bin/swingsafe")
    args = cli.build_parser()[0].parse_args(argv[1:])
    assert args.command == "up" and args.source == "osl"
    Config.load(LEG_TOML, args.sets)
    assert "SWINGSAFE_SERVICE_KEY_FILE" in svc["Environment"]


def _plan(tmp_path, **sets):
    cfg = Config()
    cfg.set("lab.state_dir", str(tmp_path / "lab"))
    for k, v in sets.items():
        cfg.set(k.replace("__", "."), v)
    return LabPlan(cfg, services=cfg["lab.services"])


def test_joining_a_lab_starts_no_router_and_connects_every_child_there(tmp_path, monkeypatch):
    monkeypatch.setenv("SWINGSAFE_SERVICE_KEY_FILE", "/etc/swingsafe/service-key-acquisition")
    p = _plan(tmp_path, lab__join="tcp/10.1.2.3:7447", lab__services="acquisition",
              lab__acquisition_python=sys.executable)
    specs = p.specs()
    assert [s.name for s in specs] == ["acquisition"]
    assert p.bus_overrides("acquisition") == {"bus.mode": "client", "bus.connect": "tcp/10.1.2.3:7447"}
    env = specs[0].env
    assert env["SWINGSAFE_SERVICE_KEY_FILE"] == "/etc/swingsafe/service-key-acquisition"
    assert "SWINGSAFE_SERVICE_KEY" not in env          # not a key derived from this up's own secret
    with pytest.raises(UserError, match="lab.join"):
        LabPlan(Config({"lab.state_dir": str(tmp_path / "l2"), "lab.join": "tcp/x:1"}), security="lab")


def test_the_acquisition_child_runs_in_the_legs_python_and_the_router_listens_where_asked(tmp_path):
    py = tmp_path / "python"
    py.write_text("")
    p = _plan(tmp_path, lab__acquisition_python=str(py), lab__router_listen="tcp/0.0.0.0:7999",
              lab__services="acquisition,estimation")
    by = {s.name: s.argv for s in p.specs()}
    assert by["acquisition"][0] == str(py) and by["estimation"][0] == sys.executable
    assert by["router"][-2:] == ["--listen", "tcp/0.0.0.0:7999"]
    with pytest.raises(UserError, match="make venv-osl"):
        _plan(tmp_path, lab__acquisition_python=str(tmp_path / "nope"))


def test_an_osl_lab_without_the_legs_environment_is_one_clear_error(tmp_path, capsys):
    import importlib.util

    if importlib.util.find_spec("opensourceleg") is None:          # the main environment: no SDK here
        with pytest.raises(UserError, match="lab.acquisition_python"):
            _plan(tmp_path, acquisition__source="osl")
    assert cli.main(["calibrate", "--source", "osl", "--out", str(tmp_path / "x.toml"), "--seconds", "1"]) == 2
    assert "leg's environment" in capsys.readouterr().err and not (tmp_path / "x.toml").exists()
