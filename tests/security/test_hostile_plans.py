"""A compromised planner (the ACL lets only planning publish plan/*, but within it planning is trusted):
well-formed plans with absurd coefficients, for the swing in progress, against the real rig.

The real ``acquisition`` service (pybullet rig, 1 kHz, reactive controller, so it takes every fresh
plan) on a loopback router; the test plays the planner: at each toe-off it publishes, every 5 ms
of the swing, plans whose splines reach ±1e6 deg (finite: taken, then clamped by the command
limiter), or have an infinite velocity (a 1e-12 s segment, refused by the rig's plan check, which
looks at angles and velocities).  The rig's
measured joints must stay within the limiter's limits (a small allowance for the PD loop) and be
finite; the rig's counters must show that the plans were taken and clamped, or refused.
"""
from __future__ import annotations

import math
import sys
import threading
import time

import msgspec
import pytest
import zenoh

from schemas.messages import GaitEvent, PlanTrajectory, SensorBatch, Spline, Status
from services.common.bus import zenoh_config
from services.common.config import registry
from tests.conftest import ROOT, ROUTER_SCRIPT, Proc, free_port, wait_port
from tests.web.lab import Reader

pytestmark = pytest.mark.integration
# the limiter clamps the set-point; the joint follows it through the rig's PD loop, which overshoots a
# limit it is slammed into at full velocity: 3.0 deg measured (knee 123.0 at a 120 deg limit)
ALLOW_DEG = 6.0


def _huge(scale: float, dur: float = 0.6) -> Spline:
    """Two quintic segments with alternating coefficients ±scale deg: finite, absurd angles."""
    c = [scale * (-1) ** k for k in range(6)]
    return Spline(knots_s=[0.0, dur / 2, dur], coeffs=[c, [-x for x in c]])


def _infinite_velocity(start: float, dur: float = 0.6) -> Spline:
    """Finite angles (1e300 deg) over a first segment 1e-12 s long: an infinite velocity where the plan
    starts.  The plan starts 10 ms ahead, so the rig keeps commanding that first sample."""
    c = [1e300] * 6
    return Spline(knots_s=[start, start + 1e-12, start + dur], coeffs=[c, c])


def test_the_command_limiter_holds_against_absurd_plans(tmp_path):
    reg = registry()
    lim = {j: (reg[f"planner.limits.{j}_min_deg"].default, reg[f"planner.limits.{j}_max_deg"].default)
           for j in ("knee", "ankle")}
    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    procs = [Proc([sys.executable, "-c", ROUTER_SCRIPT, router])]
    wait_port(port)
    acq = Proc([sys.executable, "-m", "services.cli", "service", "acquisition", "--connect", router,
                "--set", "rig.controller=reactive", "--set", "rig.seed=3"],
               env={"SWINGSAFE_STATE_DIR": str(tmp_path)}, cwd=ROOT)
    procs.append(acq)
    reader = Reader(acq)
    frames: list[tuple[float, float, float]] = []
    status: list[Status] = []
    swings: list[int] = []
    in_swing = threading.Event()
    current = {"swing": -1, "t0": 0.0}
    dec_b, dec_e, dec_s = (msgspec.json.Decoder(SensorBatch), msgspec.json.Decoder(GaitEvent),
                           msgspec.json.Decoder(dict))
    try:
        with zenoh.open(zenoh_config("client", connect=router)) as s:
            def on_batch(smp):
                for f in dec_b.decode(smp.payload.to_bytes()).frames:
                    frames.append((f.t, f.knee_deg, f.ankle_deg))

            def on_event(smp):
                e = dec_e.decode(smp.payload.to_bytes())
                if e.kind == "toe_off":
                    current.update(swing=e.swing, t0=e.t)
                    swings.append(e.swing)
                    in_swing.set()
                elif e.kind == "heel_strike":
                    in_swing.clear()

            def on_status(smp):
                d = dec_s.decode(smp.payload.to_bytes())
                if d.get("t") is None:
                    d["t"] = math.nan
                status.append(msgspec.convert(d, Status))
            subs = [s.declare_subscriber("swingsafe/sim0/sensors/batch", on_batch),
                    s.declare_subscriber("swingsafe/sim0/gait/events", on_event),
                    s.declare_subscriber("swingsafe/sim0/status/acquisition", on_status)]
            pub = s.declare_publisher("swingsafe/sim0/plan/trajectory", congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 120
            sent = {"huge": 0, "overflow": 0}
            per_swing: dict[int, int] = {}
            while time.monotonic() < deadline and len(set(swings)) < 4:
                if not in_swing.wait(0.5):
                    continue
                sw = current["swing"]
                kind = "overflow" if sw % 2 else "huge"
                per_swing[sw] = per_swing.get(sw, 0) + 1
                if kind == "overflow" and per_swing[sw] > 10:
                    # a burst only: the limiter holds the last safe command while it lasts, then the
                    # plan goes stale and the rig falls back to its own minimum-jerk swing (it walks on)
                    time.sleep(0.005)
                    continue
                t = frames[-1][0] if frames else current["t0"]
                st = max(0.0, t - current["t0"])
                if kind == "huge":
                    knee, ankle, start = _huge(1e6), _huge(-1e6), st
                else:
                    start = st + 0.01
                    knee, ankle = _infinite_velocity(start), _infinite_velocity(start)
                msg = PlanTrajectory(t=t, swing=sw, controller="reactive", status="ok", knee=knee, ankle=ankle,
                                     solve_ms=1.0, swing_time=start, swing_duration_s=0.6)
                pub.put(msgspec.json.encode(msg))
                sent[kind] += 1
                time.sleep(0.005)
            time.sleep(1.5)                  # two heartbeats with the final counters
            pub.undeclare()
            for sub in subs:
                sub.undeclare()
    finally:
        for p in reversed(procs):
            p.stop()
    assert len(set(swings)) >= 4, "the rig did not walk: " + reader.text()[-2000:]
    assert sent["huge"] > 10 and sent["overflow"] >= 10, sent
    c = status[-1].counters
    assert c.get("plans", 0) > 0, f"no hostile plan was taken: {c}"
    assert c.get("limiter.clamped", 0) > 0, f"the limiter never clamped the ±1e6 deg plans: {c}"
    # the arbiter checks a plan's angles and velocities for finiteness: an infinite-velocity plan is
    # refused before it is followed (a non-finite command that got past it would be the limiter's to
    # refuse: tests/planning/test_baseline.py); none is followed
    assert c.get("bad_plans", 0) >= 10, f"the infinite-velocity plans were not refused: {c}"
    assert frames
    for t, knee, ankle in frames:
        assert math.isfinite(knee) and math.isfinite(ankle), t
        assert lim["knee"][0] - ALLOW_DEG <= knee <= lim["knee"][1] + ALLOW_DEG, (t, knee, lim["knee"])
        assert lim["ankle"][0] - ALLOW_DEG <= ankle <= lim["ankle"][1] + ALLOW_DEG, (t, ankle, lim["ankle"])
