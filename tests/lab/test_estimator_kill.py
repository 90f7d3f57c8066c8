"""Fault: SIGKILL the estimator in mid-swing of a live lab (`swingsafe up`, reactive swings).

Within 20 ms of rig time after the last pose, every plan is a flagged fallback (stale pose,
minimum jerk from the measured joints); no plan coefficient and no measured joint is NaN or
out of range; the supervisor restarts the estimator and reactive planning resumes at a
later swing.
"""
from __future__ import annotations

import os
import signal
import time

import pytest

from tests.lab.lablive import LiveLab, built_services
from tests.lab.observer import Observer

pytestmark = [pytest.mark.fault, pytest.mark.integration]

GOOD = ("ok", "soft", "reused")
FALLBACK = ("stale_pose", "fallback_minjerk")
MINJERK = FALLBACK + ("minjerk",)     # "minjerk": the baseline the planner publishes at each toe-off


def test_kill_the_estimator_mid_swing(tmp_path, default_gp):
    names = [n for n in built_services() if n not in ("dashboard", "recorder")]
    assert {"acquisition", "estimation", "prediction", "planning"} <= set(names)
    lab = LiveLab(tmp_path, names, sets=["runtime.heartbeat_hz=10", "lab.status_hz=5", "rig.controller=reactive",
                                        "lab.backoff_initial_s=1.0", f"lab.gp_model={default_gp['model']}"])
    obs = Observer()
    try:
        session = lab.connect()
        obs.attach(session)
        assert lab.wait_heartbeats(names + ["lab"], 90), "".join(lab.lines)
        # mid-swing of a reactive swing that is being planned normally
        deadline = time.monotonic() + 60
        target = None
        while time.monotonic() < deadline and target is None:
            with obs.lock:
                plans = list(obs.plans[-30:])
            sw = [p for p in plans if p["status"] in GOOD]
            if len(sw) >= 6 and len({p["swing"] for p in sw[-6:]}) == 1:
                target = sw[-1]
            time.sleep(0.005)
        assert target is not None, f"no reactive swing planned normally: {[p['status'] for p in obs.plans[-20:]]}"
        pid = lab.status["estimation"]["pid"]
        os.kill(pid, signal.SIGKILL)
        w_kill = time.time()
        time.sleep(0.5)
        with obs.lock:
            last_pose_t = max(t for t, w in obs.est_t if w <= w_kill + 0.05)
        # the swing in which it died, and the next ones until the estimator is back
        back = lab.heartbeat_after("estimation", lab.status_n.get("estimation", 0), timeout_s=15)
        assert back is not None and back["pid"] != pid, "the supervisor did not restart the estimator"
        with obs.lock:
            est_back_t = min((t for t, w in obs.est_t if w > w_kill + 0.3), default=float("inf"))
        # reactive resumes at a later swing
        deadline = time.monotonic() + 30
        resumed = None
        while time.monotonic() < deadline and resumed is None:
            with obs.lock:
                resumed = next((p for p in obs.plans if p["t"] > est_back_t and p["status"] in GOOD
                                and p["swing"] > target["swing"]), None)
            time.sleep(0.05)
        with obs.lock:
            plans = list(obs.plans)
            joints_bad = list(obs.joints_bad)
            joints_n = obs.joints_n
        lab_st = lab.heartbeat_after("lab", lab.status_n.get("lab", 0), 5.0)
    finally:
        obs.detach()
        lab.close()
    after = [p for p in plans if last_pose_t + 0.020 < p["t"] < est_back_t and p["ctl"] == "reactive"]
    assert after, "no reactive-swing plan while the estimator was down"
    first = min(after, key=lambda p: p["t"])
    assert first["t"] - last_pose_t <= 0.020 + 0.0105, "the first plan after the stale limit came late"
    good_while_down = [p for p in after if p["status"] in GOOD]
    assert not good_while_down, f"planned on stale poses: {good_while_down[:3]}"
    assert first["status"] in FALLBACK, first
    assert all(p["status"] in MINJERK for p in after), {p["status"] for p in after}
    assert all(p["finite"] for p in plans), "a plan with non-finite coefficients"
    assert joints_n > 1000 and not joints_bad, joints_bad[:3]
    assert lab_st is not None and lab_st["counters"]["restarts.estimation"] >= 1
    assert resumed is not None, "reactive planning did not resume after the estimator came back"
    print(f"estimator killed at rig t={last_pose_t:.3f} (swing {target['swing']}); first fallback plan "
          f"{1e3 * (first['t'] - last_pose_t):.1f} ms of rig time after the last pose, status {first['status']}; "
          f"{len(after)} fallback plans; reactive again at swing {resumed['swing']}")
