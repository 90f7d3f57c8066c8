"""The lab's state folder (``lab.state_dir``): private files, and the one-lab-per-folder lock.

``up`` holds an exclusive ``flock`` on ``STATE/lab.lock`` for as long as it runs and keeps
``STATE/lab.json`` (its pid, the router endpoint, the dashboard URL, the children's pids) up to
date.  The lock is the truth: the kernel drops it when its holder dies however it dies, so
a ``lab.json`` whose lock is free is a stale record of a lab that ended, and is taken over.
"""
from __future__ import annotations

import fcntl
import json
import os
import time
from pathlib import Path

LOCK = "lab.lock"
INFO = "lab.json"


def private_dir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def read_or_make(path: Path, make) -> tuple[str, bool]:
    """The secret kept in ``path``, or a new one written there (0600). Returns (value, created)."""
    if path.exists():
        v = path.read_text().strip()
        if v:
            return v, False
    v = make()
    write_private(path, v + "\n")
    return v, True


def read_info(state: Path) -> dict:
    try:
        d = json.loads((Path(state) / INFO).read_text())
        return d if isinstance(d, dict) else {}
    except (OSError, ValueError):
        return {}


def pid_alive(pid: int) -> bool:
    """``pid`` runs (a zombie does not)."""
    try:
        with open(f"/proc/{int(pid)}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError, ValueError):
        return False


def held(state: Path) -> bool:
    """A running lab holds the lock of ``state`` (probed with a non-blocking lock, released at once)."""
    try:
        fd = os.open(Path(state) / LOCK, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


class Busy(Exception):
    """Another lab holds the state folder; ``info`` is its ``lab.json``."""

    def __init__(self, state: Path, info: dict):
        self.state, self.info = state, info
        url = info.get("url") or ("dashboard not ready yet" if info.get("dashboard") else "no dashboard")
        super().__init__(f"a lab already runs on {state} (pid {info.get('pid', '?')}, {url}); "
                         f"stop it with `swingsafe stop --set lab.state_dir={state}`")


class LabLock:
    """The exclusive lock of one state folder, and the ``lab.json`` beside it."""

    def __init__(self, state: Path):
        self.state = Path(state)
        self.fd: int | None = None
        self.stale: dict = {}               # the record of a dead lab that was taken over
        self.info: dict = {}

    def acquire(self, retry_s: float = 0.5) -> "LabLock":
        """Take the lock or raise :class:`Busy`.  Retries briefly: ``status`` probes it for a moment."""
        private_dir(self.state)
        fd = os.open(self.state / LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        deadline = time.monotonic() + retry_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    os.close(fd)
                    raise Busy(self.state, read_info(self.state)) from None
                time.sleep(0.05)
        self.fd = fd
        old = read_info(self.state)
        if old.get("pid") and old.get("pid") != os.getpid():
            self.stale = old
        self.update(pid=os.getpid(), started_wall=time.time(), url="", children={})
        return self

    def update(self, **kw) -> None:
        """Merge ``kw`` into ``lab.json`` (written whole, then renamed: readers never see half of it)."""
        self.info.update(kw)
        tmp = self.state / f".{INFO}.{os.getpid()}"
        write_private(tmp, json.dumps(self.info, indent=1, sort_keys=True) + "\n")
        os.replace(tmp, self.state / INFO)

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            (self.state / INFO).unlink()
        except OSError:
            pass
        os.close(self.fd)                   # drops the lock
        self.fd = None
