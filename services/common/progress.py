"""Progress bars for the long commands: tqdm on a terminal, nothing when stderr is piped or redirected."""
from __future__ import annotations

import sys
import threading
from contextlib import contextmanager


def bar(total: float | None = None, desc: str = "", unit: str = "it", enabled: bool = True, **kw):
    """A tqdm bar on stderr.  ``disable=None`` is tqdm's "off unless stderr is a TTY", so a command
    piped into a file or another program prints no bar and no carriage returns."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True,
                disable=None if enabled else True, **kw)


@contextmanager
def working(desc: str, enabled: bool = True):
    """A bar for one long step that reports no progress of its own (an optimiser, a fit): it shows
    the step and its elapsed time, redrawn twice a second from a thread so the terminal sees it move."""
    b = bar(desc=desc, enabled=enabled, bar_format="{desc}: {elapsed}")
    stop = threading.Event()
    th = None
    if not b.disable:
        def tick():
            while not stop.wait(0.5):
                b.refresh()
        th = threading.Thread(target=tick, name="progress", daemon=True)
        th.start()
    try:
        yield b
    finally:
        stop.set()
        if th is not None:
            th.join()
        b.close()


def each_file(paths, desc: str, enabled: bool = True):
    """Iterate over ``paths`` with a per-file bar (named after the file being read)."""
    from pathlib import Path

    paths = list(paths)
    b = bar(total=len(paths), desc=desc, unit="file", enabled=enabled)
    try:
        for p in paths:
            b.set_postfix_str(Path(p).name, refresh=False)
            yield p
            b.update(1)
    finally:
        b.close()
