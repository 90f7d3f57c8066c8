"""Least privilege in docker-compose.yml: each container sees only its own credentials.

The secrets are made as the compose ``provision`` one-shot makes them (``--split``: one folder per
container, one volume each); every file a container's command, zenoh configuration or environment
names must be in *its* folder, and nothing it does not need is there.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
import zenoh

from services.common import auth
from services.lab.provision import NEEDS, TEMPLATE_PREFIX, provision, split

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
TAKE_REQUESTS = ("acquisition", "estimation", "prediction", "planning", "recorder")


@pytest.fixture(scope="module")
def volumes(tmp_path_factory):
    d = tmp_path_factory.mktemp("compose")
    provision(d / "master", prefix=TEMPLATE_PREFIX, mtls=True)
    split(d / "master", d / "out")
    return d


def _mounts(name: str) -> dict[str, str]:
    """container path → volume name."""
    out = {}
    for v in SERVICES[name].get("volumes", []):
        src, dst = v.split(":")[:2]
        out[dst] = src
    return out


def _own_dir(name: str, volumes) -> Path:
    vol = _mounts(name)[TEMPLATE_PREFIX]
    assert vol == f"secrets-{name}", f"{name} mounts {vol} at {TEMPLATE_PREFIX}"
    prov = {dst: src for dst, src in _mounts("provision").items()}
    return volumes / "out" / Path(next(dst for dst, src in prov.items() if src == vol)).name


def _in(dir_: Path, container_path: str) -> Path:
    assert container_path.startswith(TEMPLATE_PREFIX + "/"), container_path
    return dir_ / container_path[len(TEMPLATE_PREFIX) + 1:]


def test_only_provision_mounts_the_whole_secrets_volume():
    for name, svc in SERVICES.items():
        whole = [v for v in svc.get("volumes", []) if v.split(":")[0] == "secrets"]
        assert bool(whole) == (name == "provision"), f"{name} mounts the volume holding the CA key"
    assert "--split" in SERVICES["provision"]["command"]


@pytest.mark.parametrize("name", [n for n in SERVICES if n != "provision"])
def test_each_container_has_what_it_names_and_nothing_more(name, volumes):
    own = _own_dir(name, volumes)
    files = {p.name for p in own.iterdir()}
    assert "ca.key" not in files, f"the CA key left provision: {name}"
    if name != "router":
        assert "users.txt" not in files, f"{name} holds every Zenoh password"
    named: list[str] = []
    svc = SERVICES[name]
    cmd = [str(x) for x in svc.get("command", [])]
    for i, a in enumerate(cmd):
        if a.startswith(TEMPLATE_PREFIX):
            named.append(a)
        if "=" in a and a.split("=", 1)[1].startswith(TEMPLATE_PREFIX):
            named.append(a.split("=", 1)[1])
        if a in ("--config", "-c") and cmd[i + 1].startswith(TEMPLATE_PREFIX):
            named.append(cmd[i + 1])
    for v in (svc.get("environment") or {}).values():
        if str(v).startswith(TEMPLATE_PREFIX):
            named.append(str(v))
    if name == "proxy":
        conf = (ROOT / "deploy" / "nginx-dashboard.conf").read_text()
        named += [w.rstrip(";") for w in conf.split() if w.rstrip(";").startswith(TEMPLATE_PREFIX)]
    for path in list(named):
        if path.endswith(".json5"):
            z = zenoh.Config.from_file(str(_in(own, path)))
            tls = json.loads(z.get_json("transport/link/tls"))
            named += [v for v in tls.values() if isinstance(v, str) and v.startswith(TEMPLATE_PREFIX)]
    assert named, f"{name} names no secret at all?"
    for path in named:
        assert _in(own, path).exists(), f"{name} needs {path}, which its volume does not hold"
    assert files == {f for f in NEEDS[name] if (volumes / "master" / f).exists()}
    if name in TAKE_REQUESTS:
        assert files >= {f"service-key-{name}"} and "lab-secret" not in files
        assert not [f for f in files if f.startswith("service-key-") and f != f"service-key-{name}"]
        assert svc["environment"]["SWINGSAFE_SERVICE_KEY_FILE"] == f"{TEMPLATE_PREFIX}/service-key-{name}"
        state = svc["environment"]["SWINGSAFE_STATE_DIR"]
        assert _mounts(name)[state] == f"state-{name}", "request counters survive a container restart"
    if name == "dashboard":
        assert "lab-secret" in files and "SWINGSAFE_STATE_DIR" in svc["environment"]
    if name not in ("dashboard",):
        assert "lab-secret" not in files and "dashboard.toml" not in files


def test_service_keys_are_the_hkdf_of_the_lab_secret_and_differ(volumes):
    secret = (volumes / "master" / "lab-secret").read_text().strip().encode()
    keys = {n: (volumes / "out" / n / f"service-key-{n}").read_text().strip() for n in TAKE_REQUESTS}
    assert len(set(keys.values())) == len(keys)
    for n, k in keys.items():
        assert bytes.fromhex(k) == auth.service_key(secret, n)
        assert secret.decode() not in k


def test_the_proxy_checks_the_origin_before_proxying():
    """deploy/nginx-dashboard.conf: the map's regexes (PCRE; the same in Python's re for these) let
    only no Origin or https://<the Host> through, and the location refuses the rest.  (No nginx in
    CI: the regexes are checked here, the dashboard's own check against a real server elsewhere.)"""
    import re

    conf = (ROOT / "deploy" / "nginx-dashboard.conf").read_text()
    block = conf[conf.index('map "$http_origin|$http_host" $swingsafe_origin_ok'):]
    block = block[:block.index("}")]
    pats = [re.compile(m.group(1)) for m in re.finditer(r'"~(.+?)"\s+1;', block)]
    assert len(pats) == 2 and re.search(r"default\s+0;", block)

    def ok(origin: str, host: str) -> bool:
        return any(p.search(f"{origin}|{host}") for p in pats)

    assert ok("", "dash.lab:8443")
    assert ok("https://dash.lab:8443", "dash.lab:8443")
    for origin, host in [("https://evil.example", "dash.lab:8443"), ("http://dash.lab:8443", "dash.lab:8443"),
                         ("https://dash.lab:8443.evil", "dash.lab:8443"), ("null", "dash.lab:8443"),
                         ("https://dash.lab", "dash.lab:8443"), ("https://dash.lab:8443|x", "x")]:
        assert not ok(origin, host), (origin, host)
    loc = conf[conf.index("location / {"):]
    assert loc.index("$swingsafe_origin_ok = 0") < loc.index("proxy_pass"), "checked before proxying"
    assert "proxy_set_header Host $http_host;" in conf
