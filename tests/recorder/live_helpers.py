"""Process helpers for the recorder's live tests: a recorder process and a full-rate publisher."""
from __future__ import annotations

import json
import queue
import sys
import threading
import time
from pathlib import Path

from tests.conftest import Proc

ROOT = Path(__file__).resolve().parents[2]


class Lines:
    """Collects a child's output lines on a thread; ``wait_json(key)`` returns the first JSON line with that key."""

    def __init__(self, proc: Proc):
        self.proc = proc
        self.q: queue.Queue = queue.Queue()
        self.all: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.proc.p.stdout:
            self.all.append(line)
            self.q.put(line)

    def wait_json(self, key: str, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.2)
            except queue.Empty:
                if self.proc.p.poll() is not None and self.q.empty():
                    break
                continue
            if line.startswith("{"):
                d = json.loads(line)
                if key in d:
                    return d
        raise TimeoutError(f"no {key!r} line; output:\n{''.join(self.all[-30:])}")


def start_recorder(endpoint: str, out: Path, *extra: str) -> tuple[Proc, Lines]:
    p = Proc([sys.executable, "-m", "services.cli", "record", "--out", str(out), "--connect", endpoint,
              "--session", "live-test", "--notes", "zero loss", *extra], cwd=str(ROOT))
    return p, Lines(p)


def start_loadgen(endpoint: str, seconds: float) -> tuple[Proc, Lines]:
    p = Proc([sys.executable, "-m", "tests.recorder.peers", "loadgen", endpoint, str(seconds)], cwd=str(ROOT))
    return p, Lines(p)
