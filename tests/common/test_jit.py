"""The compile cache of the numba kernels (issue 23): one folder in the venv, keyed on the kernels' sources,
filled once (``make venv`` / the Docker build / the first start) and only loaded afterwards."""
import os
import subprocess
import sys

from services.common import jit


def test_cache_lives_in_the_environment_and_follows_the_kernel_sources(tmp_path, monkeypatch):
    if not os.environ.get("SWINGSAFE_NUMBA_CACHE"):
        assert jit.CACHE_DIR.startswith(os.path.join(sys.prefix, "var", "swingsafe-numba"))
    assert os.environ["NUMBA_CACHE_DIR"] == jit.CACHE_DIR
    names = [os.path.basename(p) for p in jit.kernel_sources()]
    assert "kernel_step.py" in names and "kernel_project.py" in names
    # an edited kernel (here: a copy with one more line) gets a folder of its own, never a stale compile
    src = tmp_path / "kernel_x.py"
    src.write_text("x = 1\n")
    monkeypatch.setattr(jit, "kernel_sources", lambda: [str(src)])
    monkeypatch.setenv("SWINGSAFE_NUMBA_CACHE", str(tmp_path / "cache"))
    a = jit.cache_dir()
    src.write_text("x = 1\ny = 2\n")
    b = jit.cache_dir()
    assert a != b and a.startswith(str(tmp_path / "cache")) and os.path.isdir(b)


def test_a_new_process_loads_the_compiled_ekf_and_does_not_compile_it():
    jit.warm(quiet=True)             # this session's own (normally a no-op: make venv compiled it)
    code = ("import sys; from services.common.jit import warm; warm(); "
            "from services.estimation.kernel_step import ekf_batch as k; "
            "print(sum(k.stats.cache_hits.values()), sum(k.stats.cache_misses.values()))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    hits, misses = map(int, r.stdout.split())
    assert hits == 1 and misses == 0
    assert "compiling" not in r.stderr


def test_without_numba_the_references_run_and_say_so(monkeypatch, caplog):
    import builtins
    import logging

    from services.estimation.compiled import make_ekf
    from services.estimation.ekf import LegEKF
    from services.planning.ik_bounds import joint_bounds
    from services.planning.planner import SwingPlanner

    real = builtins.__import__

    def no_jit(name, *a, **k):
        if name == "services.common.jit":
            raise ImportError("No module named 'numba'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_jit)
    with caplog.at_level(logging.WARNING):
        ekf = make_ekf(None, None)
        sp = SwingPlanner()
    assert type(ekf) is LegEKF and sp._joint_bounds is joint_bounds
    assert sum("unavailable" in r.getMessage() for r in caplog.records) == 2
