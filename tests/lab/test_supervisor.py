"""The supervisor of `swingsafe up`, with dummy children (real processes)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from services.lab.supervisor import ChildSpec, Supervisor, descendants, process_group_members

PY = sys.executable
SLEEPER = [PY, "-c", "import time; time.sleep(100)"]
CRASHER = ["sh", "-c", "exit 3"]
STUBBORN = [PY, "-c", "import signal, time, sys; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                      "print('ready', flush=True); time.sleep(100)"]
FAMILY = ["sh", "-c", "sleep 100 & sleep 100 & wait"]       # a child with grandchildren


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


def _until(cond, timeout_s: float = 60.0) -> bool:
    """Poll ``cond`` until true (generous: a loaded machine starts Python in seconds, not milliseconds)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def _gone(pids, timeout_s: float = 10.0) -> list[int]:
    """The pids still alive once SIGKILLed processes had the time to be run and vanish."""
    _until(lambda: not [p for p in pids if _alive(p)], timeout_s)
    return [p for p in pids if _alive(p)]


def test_backoff_doubles_and_caps():
    s = Supervisor([], backoff_initial_s=0.5, backoff_max_s=3.0)
    assert [s.backoff(n) for n in (1, 2, 3, 4, 5)] == [0.5, 1.0, 2.0, 3.0, 3.0]


def test_duplicate_names_refused():
    with pytest.raises(ValueError):
        Supervisor([ChildSpec("a", SLEEPER), ChildSpec("a", SLEEPER)])


def test_crashing_child_is_restarted_with_exponential_backoff():
    sup = Supervisor([ChildSpec("crash", CRASHER), ChildSpec("ok", SLEEPER)],
                     backoff_initial_s=0.1, backoff_max_s=0.4, stable_after_s=30)
    try:
        sup.start()
        sup.run(lambda: sup.children["crash"].restarts >= 5, period_s=0.01, max_s=120.0)
    finally:
        sup.stop(2.0)
    sched = [e for e in sup.events if e.name == "crash" and e.kind == "restart_scheduled"]
    assert [e.delay_s for e in sched[:5]] == [0.1, 0.2, 0.4, 0.4, 0.4]
    assert all(e.returncode == 3 for e in sched)
    starts = sup.children["crash"].history
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    for gap, e in zip(gaps, sched):
        assert gap >= e.delay_s - 1e-6, (gaps, [e.delay_s for e in sched])
    assert sup.children["ok"].restarts == 0 and len(sup.children["ok"].history) == 1


def test_backoff_resets_after_a_stable_run():
    child = [PY, "-c", "import time; time.sleep(0.3)"]
    sup = Supervisor([ChildSpec("flaky", child)], backoff_initial_s=0.05, stable_after_s=0.2)
    try:
        sup.start()
        sup.run(lambda: sup.children["flaky"].restarts >= 3, period_s=0.01, max_s=120.0)
    finally:
        sup.stop(2.0)
    sched = [e.delay_s for e in sup.events if e.kind == "restart_scheduled"]
    assert sched[:3] == [0.05, 0.05, 0.05]


def test_no_restart_when_not_wanted():
    sup = Supervisor([ChildSpec("once", CRASHER, restart=False)], backoff_initial_s=0.05)
    try:
        sup.start()
        sup.run(lambda: any(e.kind == "gave_up" for e in sup.events), period_s=0.01, max_s=120.0)
        time.sleep(0.2)
        sup.poll()
    finally:
        sup.stop(1.0)
    assert [e.kind for e in sup.events] == ["start", "exit", "gave_up"]


def test_stop_within_3s_leaves_no_process_even_if_a_child_ignores_sigterm(tmp_path):
    sup = Supervisor([ChildSpec("sleeper", SLEEPER), ChildSpec("stubborn", STUBBORN),
                      ChildSpec("family", FAMILY), ChildSpec("router", SLEEPER, stop_stage=1)], log_dir=tmp_path)
    before = set(descendants(os.getpid()))  # what other tests left running is not this supervisor's
    sup.start()
    pgids = dict(sup.pids())
    assert len(pgids) == 4
    # the stubborn one ignores SIGTERM once it says so; the family has forked once its group has 3
    # a line of its own: the log's header line quotes the command, 'ready' included
    assert _until(lambda: "\nready\n" in (tmp_path / "stubborn.log").read_text()), "stubborn child never started"
    assert _until(lambda: len(process_group_members(pgids["family"])) >= 3)
    t0 = time.monotonic()
    codes = sup.stop(3.0)
    took = time.monotonic() - t0
    assert took < 3.0, took
    assert codes["sleeper"] == -signal.SIGTERM
    assert codes["stubborn"] == -signal.SIGKILL
    for name, pgid in pgids.items():
        assert not _gone(process_group_members(pgid)), f"{name} left processes behind"
    assert not _gone([p for p in descendants(os.getpid()) if p not in before])


def test_stop_stages_the_router_after_the_services(tmp_path):
    def child(tag):
        return [PY, "-c", textwrap.dedent(f"""
            import signal, time, sys
            def bye(*a):
                open({str(tmp_path / tag)!r}, 'w').write(repr(time.time()))
                sys.exit(0)
            signal.signal(signal.SIGTERM, bye)
            open({str(tmp_path / (tag + '.ready'))!r}, 'w').close()
            time.sleep(100)
        """)]
    sup = Supervisor([ChildSpec("router", child("router"), stop_stage=1), ChildSpec("svc", child("svc"))])
    sup.start()
    assert _until(lambda: (tmp_path / "router.ready").exists() and (tmp_path / "svc.ready").exists())
    codes = sup.stop(3.0)
    assert codes == {"router": 0, "svc": 0}
    assert float((tmp_path / "svc").read_text()) <= float((tmp_path / "router").read_text())


def test_children_die_with_a_killed_supervisor(tmp_path):
    script = textwrap.dedent(f"""
        import sys, time
        from services.lab.supervisor import ChildSpec, Supervisor
        sup = Supervisor([ChildSpec("s", {SLEEPER!r})])
        sup.start()
        print(sup.pids()["s"], flush=True)
        time.sleep(100)
    """)
    p = subprocess.Popen([PY, "-c", script], stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        child = int(p.stdout.readline())
        assert _alive(child)
        p.kill()
        p.wait(30)
        assert _until(lambda: not _alive(child), 30), "orphan left behind"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_events_describe_crashes_and_logs_are_written(tmp_path):
    got = []
    sup = Supervisor([ChildSpec("crash", ["sh", "-c", "echo boom; kill -9 $$"])], backoff_initial_s=5.0,
                     log_dir=tmp_path, on_event=got.append)
    try:
        sup.start()
        sup.run(lambda: any(e.kind == "restart_scheduled" for e in got), period_s=0.01, max_s=120.0)
    finally:
        sup.stop(1.0)
    exits = [e for e in got if e.kind == "exit"]
    assert exits and "killed by SIGKILL" in exits[0].describe()
    assert "boom" in (tmp_path / "crash.log").read_text()
    st = sup.status()["crash"]
    assert st["restarts"] == 1 and not st["alive"]


def test_planned_restart_is_not_a_crash():
    sup = Supervisor([ChildSpec("s", SLEEPER)], backoff_initial_s=0.05)
    try:
        sup.start()
        pid0 = sup.pids()["s"]
        sup.restart("s")
        pid1 = sup.pids()["s"]
        sup.poll()
    finally:
        sup.stop(2.0)
    assert pid1 != pid0 and not _gone([pid0])
    assert sup.children["s"].restarts == 0
    assert [e.kind for e in sup.events][:3] == ["start", "planned_restart", "start"]


def test_deferred_children_start_only_when_asked():
    sup = Supervisor([ChildSpec("now", SLEEPER), ChildSpec("later", SLEEPER, deferred=True)])
    try:
        sup.start()
        sup.poll()
        assert set(sup.pids()) == {"now"}
        sup.start_child("later")
        sup.start_child("later")           # once only
        assert set(sup.pids()) == {"now", "later"}
        assert len(sup.children["later"].history) == 1
    finally:
        codes = sup.stop(2.0)
    assert codes == {"now": -signal.SIGTERM, "later": -signal.SIGTERM}


def test_a_child_whose_parent_died_before_its_death_signal_was_set_signals_itself():
    """The race PR_SET_PDEATHSIG alone misses: the parent gone between fork and prctl (here: the child is
    told its parent is pid 1, so it finds itself reparented already)."""
    import functools

    from services.lab.supervisor import set_pdeathsig

    p = subprocess.Popen(SLEEPER, preexec_fn=functools.partial(set_pdeathsig, signal.SIGKILL, 1))
    assert p.wait(30) == -signal.SIGKILL
    ok = subprocess.Popen([PY, "-c", "pass"], preexec_fn=functools.partial(set_pdeathsig, signal.SIGKILL, os.getpid()))
    assert ok.wait(30) == 0
