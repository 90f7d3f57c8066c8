"""docker-compose.yml, structurally (no Docker engine here).

Every container's command must be a real ``swingsafe`` command line (parsed by the
real CLI parser), every configuration file it names must exist and parse (TOML by
the config registry, JSON5 by zenoh itself), and the mounts/ports/health checks the
lab relies on must be there.
"""
from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest
import yaml
import zenoh

from schemas import topics
from services import cli
from services.common import service_cmd
from services.common.config import Config
from services.lab.provision import TEMPLATE_PREFIX, USERS

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
APP = [n for n, s in SERVICES.items() if s.get("image", "").startswith("swingsafe")]
WORKDIR = "/opt/swingsafe"   # deploy/Dockerfile WORKDIR, where the repo files are copied


class Z:
    """A zenoh configuration as zenoh parsed it; ``z["a/b"]`` is the JSON value at that path."""

    def __init__(self, path: Path):
        self.conf = zenoh.Config.from_file(str(path))

    def __getitem__(self, key: str):
        return json.loads(self.conf.get_json(key))


def _set_values(cmd: list[str]) -> dict[str, str]:
    out = {}
    for i, a in enumerate(cmd):
        if a == "--set":
            k, v = cmd[i + 1].split("=", 1)
            out[k] = v
    return out


def _host_path(container_path: str, secrets: Path) -> Path:
    """Map a path inside a container to the file the test can read."""
    if container_path.startswith(TEMPLATE_PREFIX + "/"):
        return secrets / container_path[len(TEMPLATE_PREFIX) + 1:]
    if container_path.startswith(WORKDIR + "/"):
        return ROOT / container_path[len(WORKDIR) + 1:]
    raise AssertionError(f"{container_path}: not a path the image or the secrets volume provides")


def test_every_service_of_the_topic_map_has_a_container_and_the_router_is_there():
    for name in topics.SERVICES:
        assert name in SERVICES, f"no container for service {name}"
        assert SERVICES[name]["command"][:2] == ["service", name]
    assert SERVICES["router"]["image"].startswith("eclipse/zenoh:")
    assert "provision" in SERVICES


@pytest.mark.parametrize("name", APP)
def test_commands_parse_with_the_real_cli(name):
    svc = SERVICES[name]
    if "entrypoint" in svc:          # the provision one-shot
        ep = svc["entrypoint"]
        assert ep[:3] == ["python", "-m", "services.lab.provision"]
        from services.lab import provision

        ap_args = svc["command"]
        assert Path(provision.__file__).exists()
        assert ap_args[0] == TEMPLATE_PREFIX
        return
    cmd = svc["command"]
    assert cmd[0] in cli.COMMANDS, f"{name}: {cmd[0]} is not a swingsafe command"
    parser, _ = cli.build_parser()
    args = parser.parse_args(cmd)       # SystemExit on any unknown option
    assert args.command == "service" and args.name == name
    assert args.name in service_cmd.NODES


@pytest.mark.parametrize("name", [n for n in APP if n != "provision"])
def test_named_configuration_files_exist_and_parse(name, container_secrets):
    cmd = SERVICES[name]["command"]
    cfg_file = _host_path(cmd[cmd.index("--config") + 1], container_secrets)
    sets = [f"{k}={v}" for k, v in _set_values(cmd).items()]
    cfg = Config.load(cfg_file, sets)          # every key known, every value valid
    assert cfg["bus.mode"] == "client"
    if name == "dashboard":
        assert cfg["dashboard.passcode"] == (container_secrets / "passcode").read_text().strip()
        assert cfg["dashboard.host"] == "0.0.0.0" and cfg["dashboard.port"] == 8080
    zfile = _host_path(cfg["bus.config_file"], container_secrets)
    assert zfile.name == f"zenoh-lab-client-{name}.json5"
    data = Z(zfile)
    assert data["mode"] == "client"
    assert data["transport/auth/usrpwd/user"] == name
    pw = data["transport/auth/usrpwd/password"]
    users = dict(line.split(":", 1) for line in (container_secrets / "users.txt").read_text().split())
    assert users[name] == pw, "the rendered client password must be the router's for that user"
    ca = _host_path(data["transport/link/tls/root_ca_certificate"], container_secrets)
    assert ca.read_text().startswith("-----BEGIN CERTIFICATE-----")
    assert data["connect/endpoints"]
    for ep in data["connect/endpoints"]:
        proto, addr = ep.split("/", 1)
        assert proto == "tls"
        assert addr.rsplit(":", 1)[0] in SERVICES, f"{ep}: not a compose service name"


def test_the_router_config_parses_and_its_files_exist(container_secrets):
    r = SERVICES["router"]
    cmd = r["command"]
    zfile = _host_path(cmd[cmd.index("-c") + 1], container_secrets)
    data = Z(zfile)
    assert data["mode"] == "router"
    assert data["listen/endpoints"] and all(e.startswith("tls/") for e in data["listen/endpoints"])
    tls = data["transport/link/tls"]
    for k in ("listen_certificate", "listen_private_key", "root_ca_certificate"):
        assert _host_path(tls[k], container_secrets).exists(), k
    dict_file = _host_path(data["transport/auth/usrpwd/dictionary_file"], container_secrets)
    assert {line.split(":")[0] for line in dict_file.read_text().split()} == set(USERS)
    acl = data["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rule_ids = {r["id"] for r in acl["rules"]}
    subject_ids = {s["id"] for s in acl["subjects"]}
    for pol in acl["policies"]:
        assert set(pol["rules"]) <= rule_ids and set(pol["subjects"]) <= subject_ids
    port = int(data["listen/endpoints"][0].rsplit(":", 1)[1])
    assert any(str(p).split(":")[-1] == str(port) for p in r["ports"])
    assert "healthcheck" in r


def test_volumes_ports_healthchecks_and_restart():
    declared = set(COMPOSE["volumes"])
    for name, svc in SERVICES.items():
        for v in svc.get("volumes", []):
            src = v.split(":", 1)[0]
            if src.startswith("./"):
                assert (ROOT / src).exists(), f"{name}: {src} does not exist"
            else:
                assert src in declared, f"{name}: volume {src} not declared"
    rec = [v for v in SERVICES["recorder"]["volumes"] if v.startswith("recordings:")]
    assert rec and _set_values(SERVICES["recorder"]["command"])["recorder.dir"] == rec[0].split(":")[1]
    assert any(str(p).endswith(":8080") for p in SERVICES["dashboard"]["ports"])
    assert any(str(p).endswith(":8443") for p in SERVICES["proxy"]["ports"])
    for name in topics.SERVICES:
        svc = SERVICES[name]
        assert svc["restart"] == "unless-stopped"
        hc = svc["healthcheck"]["test"]
        assert hc[:4] == ["CMD", "python", "-m", "services.lab.health"] and hc[4] == name
        from services.lab import health

        a = shlex.join(hc[4:])
        assert health.main.__module__ == "services.lab.health" and a
        assert svc["depends_on"]["router"]["condition"] == "service_healthy"


def test_proxy_config_names_existing_files(container_secrets):
    conf = (ROOT / "deploy" / "nginx-dashboard.conf").read_text()
    names = [w.rstrip(";") for w in conf.split() if w.rstrip(";").startswith(TEMPLATE_PREFIX)]
    assert len(names) == 3
    for n in names:
        assert _host_path(n, container_secrets).exists(), n
    assert "proxy_set_header Upgrade $http_upgrade;" in conf and "auth_basic_user_file" in conf
    assert "dashboard:8080" in conf


def test_dockerfile_copies_what_exists_and_enters_swingsafe():
    df = (ROOT / "deploy" / "Dockerfile").read_text()
    assert df.startswith("#") and "FROM python:3.11-slim" in df
    for line in df.splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (ROOT / src).exists(), f"Dockerfile copies {src}, which does not exist"
    assert 'ENTRYPOINT ["python", "-m", "services.lab.entry"]' in df
    assert "pip install --no-cache-dir ." in df
