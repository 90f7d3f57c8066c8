"""Configuration: defaults, TOML, --set, and refusal of bad values naming the key and range."""
import subprocess
import sys
import tomllib

import pytest

from services.common.config import Config, ConfigError, registry


def test_every_param_documented_with_unit_and_valid_default():
    for key, p in registry().items():
        assert p.doc and "." in key
        assert p.coerce(p.default) == p.default or p.kind is list


def test_defaults_print_as_parseable_toml_and_round_trip(tmp_path):
    text = Config().to_toml()
    data = tomllib.loads(text)
    assert data["leg"]["thigh_length_m"] == 0.43
    f = tmp_path / "c.toml"
    f.write_text(text)
    assert Config.load(f).as_dict() == Config().as_dict()


def test_set_overrides_and_types(tmp_path):
    cfg = Config.load(None, ["leg.thigh_length_m=0.45", "bus.mode=client", "leg.imu_offset_m=[0.0, 0.0, -0.2]"])
    assert cfg["leg.thigh_length_m"] == 0.45 and cfg["bus.mode"] == "client"
    assert cfg["leg.imu_offset_m"] == [0.0, 0.0, -0.2]


@pytest.mark.parametrize("setting, fragment", [
    ("leg.thigh_length_m=2.0", "[0.25, 0.6]"),
    ("leg.thigh_length_m=abc", "leg.thigh_length_m"),
    ("leg.thigh_length_m=nan", "leg.thigh_length_m"),
    ("bus.mode=router", "one of"),
    ("leg.nope=1", "unknown configuration key"),
    ("bus.multicast_scouting=3", "true or false"),
    ("leg.imu_offset_m=[1, 2]", "leg.imu_offset_m"),
])
def test_bad_values_refused_with_key_and_range(setting, fragment):
    with pytest.raises(ConfigError) as e:
        Config.load(None, [setting])
    assert fragment in str(e.value)


def test_refused_update_changes_nothing():
    cfg = Config()
    with pytest.raises(ConfigError):
        cfg.update({"leg.thigh_length_m": 0.5, "leg.shank_length_m": 9.0})
    assert cfg["leg.thigh_length_m"] == 0.43


def test_bad_toml_file_names_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[leg\nthigh = ")
    with pytest.raises(ConfigError, match="bad.toml"):
        Config.load(f)
    f.write_text("[leg]\nthigh_lenght_m = 0.4\n")
    with pytest.raises(ConfigError, match="did you mean 'leg.thigh_length_m'"):
        Config.load(f)


def test_cli_exit_code_2_and_one_line_message(tmp_path):
    r = subprocess.run([sys.executable, "-m", "services.cli", "config", "--set", "leg.thigh_length_m=5"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "leg.thigh_length_m" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "services.cli", "config", "--defaults"], capture_output=True, text=True)
    assert r.returncode == 0 and tomllib.loads(r.stdout)


def test_help_lists_the_contract_commands():
    r = subprocess.run([sys.executable, "-m", "services.cli", "--help"], capture_output=True, text=True)
    for cmd in ["up", "simulate", "train-gp", "analyze", "experiment", "bench", "record", "replay", "recover",
                "eval-gp", "tune-ekf", "config"]:
        assert cmd in r.stdout


AWKWARD = ["line one\nline two", "tab\there", 'say "hi"', "back\\slash \\n not a newline", "ünïcødé ✓ 日本",
           "it's 'single'", "trailing space ", "#not a comment", "= [not] {toml}", "\x7f\x01 control", ""]


@pytest.mark.parametrize("text", AWKWARD, ids=range(len(AWKWARD)))
def test_to_toml_round_trips_awkward_strings_through_tomllib(tmp_path, text):
    """The hand-written writer produced invalid TOML for \\n and \\t; tomli-w writes every string."""
    cfg = Config()
    cfg.set("recorder.notes", text)
    cfg.set("gait.user_gait_csv", text)
    out = cfg.to_toml()
    data = tomllib.loads(out)
    assert data["recorder"]["notes"] == text and data["gait"]["user_gait_csv"] == text
    f = tmp_path / "c.toml"
    f.write_text(out, encoding="utf-8")
    assert Config.load(f).as_dict() == cfg.as_dict()


def test_config_defaults_cli_output_round_trips_with_awkward_set(tmp_path):
    text = "multi\nline\t\"quoted\" ü"
    f = tmp_path / "in.toml"
    import tomli_w

    f.write_text(tomli_w.dumps({"recorder": {"notes": text}}))
    r = subprocess.run([sys.executable, "-m", "services.cli", "config", "--config", str(f)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert tomllib.loads(r.stdout)["recorder"]["notes"] == text
    flat = {}
    for sec, vals in tomllib.loads(r.stdout).items():
        for k, v in (vals.items() if isinstance(vals, dict) else []):
            if not isinstance(v, dict):
                flat[f"{sec}.{k}"] = v
    assert Config.load(f).as_dict().items() >= {k: v for k, v in flat.items()}.items()
