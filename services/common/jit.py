"""Compiled kernels (numba) and their one compile cache (issue 23).

Every hot-path kernel (``services/*/kernel_*.py``) is decorated with :func:`njit` from here, so that

* they are compiled with the same options (``cache=True``, ``nogil``, numpy's error model: a division by
  zero gives inf/NaN, as the float path of the reference then fails its gates, instead of raising);
* their cache lives in one folder that ``make venv`` / ``make demo`` / ``make test`` and the Docker image all
  reuse: ``$SWINGSAFE_NUMBA_CACHE`` if set, else ``<venv>/var/swingsafe-numba`` (``sys.prefix``, writable in a
  venv and in the image's build step), else ``~/.cache/swingsafe-numba``.  The folder's last part is a hash
  of the kernels' sources, so an edited kernel (or a kernel that calls an edited one: numba only checks the
  calling function's own file) is never served a stale compiled version;
* :func:`warm` compiles (or loads) them all once, at install (``python -m services.common.jit``, run by the
  Makefile's venv step and the Dockerfile) or at a service's first start, and says so with the time it took.
  Nothing is compiled in a control loop: the kernels' signatures are fixed (float64/int64 arrays) and
  :func:`warm` calls each once with arrays of those types before the loop starts.
"""
from __future__ import annotations

import glob
import hashlib
import os
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))     # services/


def kernel_sources() -> list[str]:
    """The files whose compiled code is cached: every ``services/*/kernel_*.py``."""
    return sorted(glob.glob(os.path.join(_ROOT, "*", "kernel_*.py")))


def _source_hash() -> str:
    h = hashlib.sha256()
    for path in kernel_sources():
        h.update(os.path.basename(path).encode())
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:16]


def _writable(path: str) -> bool:
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return False
    return os.access(path, os.W_OK)


def cache_dir() -> str:
    """Where the compiled kernels are cached (see the module's docstring)."""
    tag = _source_hash()
    env = os.environ.get("SWINGSAFE_NUMBA_CACHE")
    for base in ([env] if env else []) + [os.path.join(sys.prefix, "var", "swingsafe-numba"),
                                          os.path.join(os.path.expanduser("~"), ".cache", "swingsafe-numba")]:
        path = os.path.join(base, tag)
        if _writable(path):
            return path
    import tempfile

    return os.path.join(tempfile.gettempdir(), "swingsafe-numba", tag)


CACHE_DIR = cache_dir()
os.environ["NUMBA_CACHE_DIR"] = CACHE_DIR          # numba reads it at import ...
import numba  # noqa: E402

numba.config.CACHE_DIR = CACHE_DIR                 # ... and this, should numba have been imported before us


def njit(fn=None, **kw):
    """``numba.njit`` with the project's options (cached, no GIL, numpy's float error model)."""
    opts = dict(cache=True, nogil=True, error_model="numpy")
    opts.update(kw)
    if fn is None:
        return lambda f: numba.njit(**opts)(f)
    return numba.njit(**opts)(fn)


def is_cached(name: str) -> bool:
    """Whether a kernel function called ``name`` has an index in the cache (then it is loaded, not compiled)."""
    return bool(glob.glob(os.path.join(CACHE_DIR, "**", f"*{name}-*.nbi"), recursive=True))


_WARM: set[str] = set()


def warm(quiet: bool = False, stream=None) -> float:
    """Compile (or load from the cache) every kernel once; prints what it does and how long it took.

    Returns the seconds it took.  Called at install (``python -m services.common.jit``) and by the
    services at start, before their loop.
    """
    from services.estimation.kernel_step import warm_up as ekf_warm_up

    from services.planning.kernel_ik import warm_up as ik_warm_up

    todo = [("ekf_batch", ekf_warm_up), ("joint_bounds_kernel", ik_warm_up)]
    out = stream or sys.stderr
    t0 = time.perf_counter()
    for name, fn in todo:
        if name in _WARM:
            continue
        cached = is_cached(name)
        if not cached and not quiet:
            print(f"swingsafe: compiling the {name} kernels (numba, once; cache {CACHE_DIR}) ...", file=out,
                  flush=True)
        t1 = time.perf_counter()
        fn()
        _WARM.add(name)
        if not cached and not quiet:
            print(f"swingsafe: compiled {name} in {time.perf_counter() - t1:.1f} s", file=out, flush=True)
    return time.perf_counter() - t0


if __name__ == "__main__":
    s = warm()
    print(f"swingsafe: kernels ready in {s:.1f} s (cache {CACHE_DIR})")
