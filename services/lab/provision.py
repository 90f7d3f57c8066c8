"""Lab secrets: a CA, the router's TLS certificate, one password per service, the lab secret.

``python -m services.lab.provision OUT_DIR [--hosts router,localhost,127.0.0.1]
[--prefix /etc/swingsafe/secrets] [--router tls/router:7447] [--keep-existing]``

writes into OUT_DIR (mode 0711; every secret in it 0600):

* ``ca.pem`` / ``ca.key``: the lab CA (keep ``ca.key`` off the service hosts);
* ``router.pem`` / ``router.key``: the router certificate, valid for ``--hosts``;
* ``users.txt``: the router's ``<user>:<password>`` dictionary (one user per service);
* ``zenoh-lab-router.json5`` and ``zenoh-lab-client-<user>.json5``: the templates of
  ``deploy/`` rendered with those paths and passwords;
* ``dashboard.pem`` / ``dashboard.key``, ``proxy-htpasswd`` (user ``lab``) and
  ``proxy-password``: for the TLS + basic-auth reverse proxy in front of the dashboard;
* ``lab-secret``: the root of signed parameter requests (``SWINGSAFE_LAB_SECRET``): only the
  dashboard holds it; ``service-key-<service>``: each service's own verification key, derived
  from it (HKDF, ``services.common.auth.service_key``; ``SWINGSAFE_SERVICE_KEY_FILE``), which
  cannot sign for any other service;
* with ``--mtls``: ``client-<user>.pem`` / ``.key``, a client certificate per user signed by the
  lab CA, and the router requires one (``enable_mtls``); the clients present theirs;
* ``passcode``: the clinician passcode of the dashboard, and ``dashboard.toml``, the
  dashboard container's configuration holding it (so it is never on a command line).

``--split DIR`` then copies into ``DIR/<container>/`` only what that container needs
(:data:`NEEDS`; the compose file mounts one such volume per container): ``ca.key`` is in none.

Nothing here is committed: run it per deployment.  It needs the ``openssl`` CLI.
"""
from __future__ import annotations

import argparse
import os
import secrets
import shutil
import signal
import subprocess
import sys
from pathlib import Path

# Users of the lab router: one per service, plus ``lab`` (the supervisor of ``swingsafe up``).
USERS = ("acquisition", "estimation", "prediction", "planning", "recorder", "dashboard", "lab")
TEMPLATE_PREFIX = "/etc/swingsafe/secrets"
TEMPLATE_ROUTER = "tls/router:7447"
PASSWORD_PLACEHOLDER = "@PASSWORD@"
DEPLOY_DIR = Path(__file__).resolve().parents[2] / "deploy"


class ProvisionError(RuntimeError):
    pass


def _dies_with_us():
    from services.lab.child import dies_with_parent

    return dies_with_parent(signal.SIGKILL)


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise ProvisionError("the openssl command is needed to make the lab certificates")
    r = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True, timeout=60, preexec_fn=_dies_with_us())
    if r.returncode != 0:
        raise ProvisionError(f"openssl {args[0]} failed: {r.stderr.strip()[:400]}")


def _san(hosts: list[str]) -> str:
    out = []
    for h in hosts:
        parts = h.split(".")
        is_ip = (len(parts) == 4 and all(p.isdigit() for p in parts)) or ":" in h
        out.append(("IP:" if is_ip else "DNS:") + h)
    return ",".join(out)


_EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def make_ca(out: Path, days: int = 825) -> None:
    """A P-256 lab CA: ``ca.pem`` / ``ca.key``."""
    _openssl("req", "-x509", *_EC, "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days),
             "-subj", "/CN=SwingSafe lab CA", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=out)


def make_server_cert(out: Path, name: str, hosts: list[str], days: int = 825) -> None:
    """``{name}.pem`` / ``{name}.key``: a TLS server certificate signed by the lab CA, valid for ``hosts``."""
    _openssl("req", *_EC, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={hosts[0]}", cwd=out)
    (out / f"{name}.ext").write_text(
        "basicConstraints=critical,CA:FALSE\n"
        "keyUsage=critical,digitalSignature,keyEncipherment\n"
        "extendedKeyUsage=serverAuth\n"
        f"subjectAltName={_san(hosts)}\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", str(days), "-extfile", f"{name}.ext", cwd=out)
    for f in (f"{name}.csr", f"{name}.ext", "ca.srl"):
        (out / f).unlink(missing_ok=True)


def make_client_cert(out: Path, user: str, days: int = 825) -> None:
    """``client-{user}.pem`` / ``.key``: a TLS client certificate (CN = the user) signed by the lab CA."""
    name = f"client-{user}"
    _openssl("req", *_EC, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={user}", cwd=out)
    (out / f"{name}.ext").write_text("basicConstraints=critical,CA:FALSE\n"
                                     "keyUsage=critical,digitalSignature,keyEncipherment\n"
                                     "extendedKeyUsage=clientAuth\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", str(days), "-extfile", f"{name}.ext", cwd=out)
    for f in (f"{name}.csr", f"{name}.ext", "ca.srl"):
        (out / f).unlink(missing_ok=True)
    os.chmod(out / f"{name}.key", 0o600)
    os.chmod(out / f"{name}.pem", 0o644)


MTLS_CLIENT = """        verify_name_on_connect: true,
        // mTLS (provision --mtls): this client's certificate, signed by the lab CA
        enable_mtls: true,
        connect_certificate: "{prefix}/client-{user}.pem",
        connect_private_key: "{prefix}/client-{user}.key","""


def make_certs(out: Path, hosts: list[str], dashboard_hosts: list[str] | None = None) -> None:
    make_ca(out)
    make_server_cert(out, "router", hosts)
    make_server_cert(out, "dashboard", dashboard_hosts or ["localhost", "127.0.0.1"])


def htpasswd_line(user: str, password: str) -> str:
    """An nginx ``auth_basic_user_file`` line (apr1-MD5 via ``openssl passwd``)."""
    exe = shutil.which("openssl")
    if exe is None:
        raise ProvisionError("the openssl command is needed to hash the proxy password")
    r = subprocess.run([exe, "passwd", "-apr1", "-stdin"], input=password, capture_output=True,
                       text=True, timeout=30, preexec_fn=_dies_with_us())
    if r.returncode != 0:
        raise ProvisionError(f"openssl passwd failed: {r.stderr.strip()[:200]}")
    return f"{user}:{r.stdout.strip()}\n"


def render(template: str, prefix: str, password: str | None = None, router: str | None = None) -> str:
    """A deploy/ template with the secrets directory, the password and the router endpoint filled in."""
    text = template.replace(TEMPLATE_PREFIX, prefix.rstrip("/"))
    if password is not None:
        text = text.replace(PASSWORD_PLACEHOLDER, password)
    if router is not None:
        text = text.replace(f'"{TEMPLATE_ROUTER}"', f'"{router}"')
    return text


def _write(path: Path, text: str, mode: int = 0o600) -> None:
    path.write_text(text)
    os.chmod(path, mode)


def provision(out_dir: str | Path, hosts: list[str] | tuple[str, ...] = ("router", "localhost", "127.0.0.1"),
              prefix: str | None = None, router: str | None = None, keep_existing: bool = False,
              users: tuple[str, ...] = USERS, listen: str | None = None,
              dashboard_hosts: list[str] | tuple[str, ...] | None = None, mtls: bool = False) -> dict:
    """Write every lab secret into ``out_dir``; return {"dir", "passwords", "lab_secret", "passcode"}.

    ``prefix`` is where the directory is seen by the processes that read it (default:
    ``out_dir`` itself); ``router`` replaces the clients' ``tls/router:7447``; ``listen``
    replaces the router's listen endpoint.  With ``keep_existing``, a directory that was
    already provisioned is left as it is (the compose ``provision`` service).  ``mtls``: client
    certificates, and a router that requires them.
    """
    out = Path(out_dir).resolve()
    if keep_existing and (out / "users.txt").exists() and (out / "lab-secret").exists():
        return load(out)
    out.mkdir(parents=True, exist_ok=True)
    # 0711: other users (the proxy's worker) may open a file by name if the file allows it;
    # only the certificates and the hashed proxy-htpasswd do (0644), every secret is 0600
    os.chmod(out, 0o711)
    make_certs(out, list(hosts), list(dashboard_hosts) if dashboard_hosts else None)
    prefix = prefix or str(out)
    passwords = {u: secrets.token_urlsafe(24) for u in users}
    _write(out / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    router_t = (DEPLOY_DIR / "zenoh-lab-router.json5").read_text()
    rt = render(router_t, prefix)
    if mtls:
        rt = rt.replace("enable_mtls: false,", "enable_mtls: true,       // provision --mtls: clients need a lab-CA certificate")
        for u in users:
            make_client_cert(out, u)
    if listen:
        rt = rt.replace('"tls/[::]:7447"', f'"{listen}"')
    _write(out / "zenoh-lab-router.json5", rt)
    for u in users:
        t = (DEPLOY_DIR / f"zenoh-lab-client-{u}.json5").read_text()
        text = render(t, prefix, passwords[u], router)
        if mtls:
            text = text.replace("        verify_name_on_connect: true,",
                                MTLS_CLIENT.format(prefix=prefix.rstrip("/"), user=u))
        _write(out / f"zenoh-lab-client-{u}.json5", text)
    lab_secret = secrets.token_hex(32)
    _write(out / "lab-secret", lab_secret + "\n")
    from services.common.auth import service_key

    for u in users:
        if u != "lab":
            _write(out / f"service-key-{u}", service_key(lab_secret.encode(), u).hex() + "\n")
    passcode = secrets.token_urlsafe(9)
    _write(out / "passcode", passcode + "\n")
    # the dashboard container's configuration: the passcode, reachable by the proxy on the compose network
    # behind the proxy: the browser's Host names a --dashboard-hosts entry, and the proxy (a private
    # address of the compose network) tells the browser's address in X-Forwarded-For
    _write(out / "dashboard.toml", '[bus]\nmode = "client"\nmulticast_scouting = false\n\n'
           f'[dashboard]\nhost = "0.0.0.0"\nport = 8080\npasscode = "{passcode}"\n'
           f'allowed_hosts = "{",".join(dashboard_hosts or ["localhost", "127.0.0.1"])}"\n'
           'trusted_proxies = "10.0.0.0/8,172.16.0.0/12,192.168.0.0/16"\n')
    proxy_pw = secrets.token_urlsafe(12)
    _write(out / "proxy-password", proxy_pw + "\n")
    _write(out / "proxy-htpasswd", htpasswd_line("lab", proxy_pw), 0o644)
    for f in ("ca.key", "router.key", "dashboard.key"):
        os.chmod(out / f, 0o600)
    for f in ("ca.pem", "router.pem", "dashboard.pem"):
        os.chmod(out / f, 0o644)
    return load(out)


# what each container of docker-compose.yml (or each machine) needs, and nothing else
NEEDS: dict[str, tuple[str, ...]] = {
    "router": ("zenoh-lab-router.json5", "router.pem", "router.key", "ca.pem", "users.txt"),
    **{u: ("ca.pem", f"zenoh-lab-client-{u}.json5", f"service-key-{u}", f"client-{u}.pem", f"client-{u}.key")
       for u in ("acquisition", "estimation", "prediction", "planning", "recorder")},
    "dashboard": ("ca.pem", "zenoh-lab-client-dashboard.json5", "lab-secret", "dashboard.toml",
                  "client-dashboard.pem", "client-dashboard.key"),
    "proxy": ("dashboard.pem", "dashboard.key", "proxy-htpasswd"),
}


def split(master: str | Path, out_root: str | Path) -> dict[str, list[str]]:
    """Copy into ``out_root/<container>/`` only that container's files (modes kept); returns what went where."""
    master, out_root = Path(master), Path(out_root)
    done = {}
    for name, files in NEEDS.items():
        d = out_root / name
        d.mkdir(parents=True, exist_ok=True)
        os.chmod(d, 0o711)
        done[name] = []
        for f in files:
            src = master / f
            if not src.exists():          # client certificates exist only with --mtls
                continue
            dst = d / f
            shutil.copyfile(src, dst)
            os.chmod(dst, src.stat().st_mode & 0o777)
            done[name].append(f)
    return done


def load(out_dir: str | Path) -> dict:
    out = Path(out_dir).resolve()
    pw = {}
    for line in (out / "users.txt").read_text().splitlines():
        if ":" in line:
            u, p = line.split(":", 1)
            pw[u] = p
    return {"dir": out, "passwords": pw,
            "lab_secret": (out / "lab-secret").read_text().strip(),
            "passcode": (out / "passcode").read_text().strip()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.lab.provision", description=__doc__.split("\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--hosts", default="router,localhost,127.0.0.1",
                    help="comma-separated names/IPs the router certificate is valid for (first = CN)")
    ap.add_argument("--prefix", default=None, help="where the services see OUT_DIR (default: OUT_DIR)")
    ap.add_argument("--router", default=None, help="router endpoint for the clients (default tls/router:7447)")
    ap.add_argument("--dashboard-hosts", default="localhost,127.0.0.1",
                    help="names/IPs the dashboard proxy certificate is valid for")
    ap.add_argument("--keep-existing", action="store_true", help="do nothing if OUT_DIR is provisioned")
    ap.add_argument("--mtls", action="store_true", help="client certificates; the router requires them")
    ap.add_argument("--split", metavar="DIR", help="then copy each container's files only into DIR/<container>/")
    a = ap.parse_args(argv)
    try:
        info = provision(a.out_dir, [h.strip() for h in a.hosts.split(",") if h.strip()], a.prefix,
                         a.router, a.keep_existing,
                         dashboard_hosts=[h.strip() for h in a.dashboard_hosts.split(",") if h.strip()],
                         mtls=a.mtls)
        if a.split:
            split(info["dir"], a.split)
    except (ProvisionError, OSError) as e:
        print(f"provision: {e}", file=sys.stderr)
        return 2
    print(f"lab secrets in {info['dir']} (keep ca.key offline; copy only what each host needs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
