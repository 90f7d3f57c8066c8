"""``swingsafe up`` as a child process that never outlives its parent: :class:`LabChild`.

For commands and fixtures that run a live lab for a while (``experiment --live``, ``bench``,
tests)::

    with LabChild(state_dir, services="acquisition,estimation,planning,recorder",
                  sets=["recorder.dir=out"]) as lab:
        lab.url, lab.pid, lab.endpoint      # ready: the dashboard accepts connections
        ...
    # stopped: SIGTERM, the services in order (the recorder finalises its file), then the router

However the parent ends, the lab ends with it and the recorder's file is complete:
* normally or by exception: ``__exit__`` stops it (SIGTERM, then SIGKILL after ``grace_s``);
* SIGTERM or SIGHUP of the parent: while a lab runs they raise :class:`SystemExit` in the
  parent's main thread (:func:`signals_as_exit`), so ``__exit__`` runs; SIGINT is
  KeyboardInterrupt already.  ``up`` is in a session of its own: a terminal's Ctrl-C reaches
  only the parent, which then stops it;
* SIGKILL of the parent: ``PR_SET_PDEATHSIG`` sends ``up`` SIGTERM, a clean stop as above.

Readiness is ``up``'s own ``READY=1``, received on a private ``$NOTIFY_SOCKET`` (the protocol
systemd uses), the URL then from the state folder's ``lab.json``.  Start it from the thread that
lives as long as the lab (the death signal follows the forking thread, not the process).
"""
from __future__ import annotations

import contextlib
import functools
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from services.lab.supervisor import set_pdeathsig


class LabError(RuntimeError):
    """The lab did not come up; the message ends with the tail of its output."""


def _preexec(sig: int, parent: int, then) -> None:      # between fork and exec
    set_pdeathsig(sig, parent)
    if then is not None:
        then()


def dies_with_parent(sig: int = signal.SIGTERM, then=None):
    """A ``preexec_fn`` for ``subprocess.Popen``: the child gets ``sig`` when this process dies;
    ``then``: another preexec function to run after (a priority)."""
    return functools.partial(_preexec, int(sig), os.getpid(), then)


def _raise_exit(signum, _frame):
    raise SystemExit(128 + signum)


@contextlib.contextmanager
def signals_as_exit(signals=(signal.SIGTERM, signal.SIGHUP)):
    """SIGTERM/SIGHUP raise SystemExit in the main thread (so ``finally`` and ``__exit__`` run);
    only where the default action (die at once) is installed; restored afterwards."""
    old = {}
    if threading.current_thread() is threading.main_thread():
        for s in signals:
            if signal.getsignal(s) is signal.SIG_DFL:
                old[s] = signal.signal(s, _raise_exit)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def _signals_held(signals=(signal.SIGTERM, signal.SIGHUP, signal.SIGINT)):
    """A second signal must not cut a stop short: held until the lab is reaped, then delivered."""
    main = threading.current_thread() is threading.main_thread()
    if main:
        signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        if main:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, signals)


class LabChild:
    """``swingsafe up`` with the given services, configuration and state folder, as a child."""

    def __init__(self, state_dir, *, services: str | None = None, port: int | None = None,
                 router_port: int | None = None, config: str | None = None, sets=(), security: str | None = None,
                 cwd=None, env: dict | None = None, ready_timeout_s: float = 300.0, grace_s: float = 10.0,
                 max_s: float | None = None):
        self.state_dir = Path(state_dir).resolve()
        argv = [sys.executable, "-m", "services.cli", "up"]
        for flag, v in (("--services", services), ("--port", port), ("--config", config),
                        ("--security", security), ("--max-s", max_s)):
            if v is not None:
                argv += [flag, str(v)]
        for s in [f"lab.state_dir={self.state_dir}", *([f"lab.router_port={router_port}"] if router_port else []),
                  *sets]:
            argv += ["--set", s]
        self.argv = argv
        self.cwd, self.env = cwd, env
        self.ready_timeout_s, self.grace_s = ready_timeout_s, grace_s
        self.proc: subprocess.Popen | None = None
        self.info: dict = {}
        self.log = self.state_dir / "logs" / "up.log"
        self._tmp = self._sock = None
        self._signals = None

    # ------------------------------------------------------------------ facts
    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc is not None else 0

    @property
    def url(self) -> str:
        return self.info.get("url", "")

    @property
    def endpoint(self) -> str:
        return self.info.get("endpoint", "")

    def output(self, tail: int = 3000) -> str:
        try:
            return self.log.read_text(errors="replace")[-tail:]
        except OSError:
            return ""

    # ------------------------------------------------------------------ life
    def start(self) -> "LabChild":
        from services.lab.state import private_dir

        private_dir(self.log.parent.parent)
        private_dir(self.log.parent)
        self._tmp = tempfile.mkdtemp(prefix="swingsafe-notify-")
        addr = os.path.join(self._tmp, "notify")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.bind(addr)
        env = dict(os.environ if self.env is None else self.env, NOTIFY_SOCKET=addr, PYTHONUNBUFFERED="1")
        with open(self.log, "ab", buffering=0) as out:
            self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                         env=env, cwd=self.cwd, start_new_session=True, close_fds=True,
                                         preexec_fn=dies_with_parent(signal.SIGTERM))
        return self

    def wait_ready(self, timeout_s: float | None = None) -> "LabChild":
        """Until ``up`` says READY=1; :class:`LabError` if it exits or the time runs out first."""
        from services.lab.state import read_info

        deadline = time.monotonic() + (self.ready_timeout_s if timeout_s is None else timeout_s)
        self._sock.settimeout(0.2)
        while time.monotonic() < deadline:
            try:
                msg = self._sock.recv(4096).decode(errors="replace")
            except socket.timeout:
                msg = ""
            if "READY=1" in msg.split("\n"):
                self.info = read_info(self.state_dir)
                return self
            if self.proc.poll() is not None:
                break
        rc = self.proc.poll()
        why = f"exited with code {rc}" if rc is not None else "was not ready in time"
        raise LabError(f"swingsafe up {why}; its output ends:\n{self.output()}")

    def stop(self, grace_s: float | None = None) -> int | None:
        """SIGTERM (a clean stop, the recorder's file finalised), SIGKILL of its group after ``grace_s``."""
        p = self.proc
        with _signals_held():                         # cleaned up whole before a held signal goes on
            if p is not None and p.poll() is None:
                try:
                    p.send_signal(signal.SIGTERM)
                    p.wait(self.grace_s if grace_s is None else grace_s)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(p.pid, signal.SIGKILL)      # its children follow (their own death signal)
                    p.wait()
            if self._sock is not None:
                self._sock.close()
                self._sock = None
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)
                self._tmp = None
        return p.returncode if p is not None else None

    def __enter__(self) -> "LabChild":
        self._signals = signals_as_exit()
        self._signals.__enter__()
        try:
            self.start().wait_ready()
        except BaseException:
            self.__exit__(*sys.exc_info())
            raise
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            if self._signals is not None:
                self._signals.__exit__(None, None, None)
                self._signals = None
