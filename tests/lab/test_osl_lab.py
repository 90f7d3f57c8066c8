"""The whole lab with an Open Source Leg in offline mode (issue 24).

`swingsafe up` with ``acquisition.source = osl``: the acquisition child runs in the leg's own
environment (.venv-osl: opensourceleg 3.5, numpy < 2) on the SDK's offline devices, which are fed
the sample walk's recorded sensor values through the OSL source's unit conversion; the estimator,
the predictor, the planner, the recorder and the dashboard are the main environment's, unchanged.
The recording must hold the same frames, the lab's estimates and reactive plans, the leg's safety
modes; what the SDK actuators received must be in impedance mode, in the joints' units and
limits, one command per tick.  The tick timing is printed (a timing decides nothing here)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from services.acquisition.osl.feed import write_feed
from services.common import mcap_io
from services.common.config import Config
from services.common.safety import limits_from_config
from tests.acquisition.test_osl_env import osl_python
from tests.conftest import ROOT
from tests.lab.lablive import LiveLab, built_services

SAMPLE = ROOT / "recordings" / "samples" / "walking_10s.mcap"
SECONDS = 4.5


def test_the_whole_lab_runs_on_an_offline_open_source_leg(tmp_path, default_gp):
    py = osl_python()                      # fails, saying how to build it, when .venv-osl is missing
    names = built_services()
    assert {"acquisition", "estimation", "prediction", "planning", "recorder", "dashboard"} <= set(names), names
    cfg = Config()
    sets = {"acquisition.source": "osl", "osl.offline": True, "rig.controller": "reactive",
            "osl.knee_encoder_sign": -1.0, "osl.knee_encoder_zero_deg": 11.0, "osl.homing_s": 0.5}
    for k, v in sets.items():
        cfg.set(k, v)
    feed, log, rec = tmp_path / "walk.npz", tmp_path / "commands.npz", tmp_path / "rec" / "osl.mcap"
    n_rows = write_feed(SAMPLE, feed, cfg, seconds=SECONDS)
    lab = LiveLab(tmp_path, names, sets=[f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in sets.items()] + [
        f"osl.offline_feed={feed}", f"osl.offline_command_log={log}",
        "osl.offline_feed_wait=estimation,prediction,planning,recorder,dashboard", f"lab.acquisition_python={py}",
        f"lab.gp_model={default_gp['model']}", "recorder.autostart=true", f"recorder.out={rec}"])
    try:
        lab.connect()
        assert lab.wait_heartbeats(names + ["lab"], 120), "".join(lab.lines) + lab.log("acquisition")
        acq = lab.status["acquisition"]
        deadline = time.monotonic() + SECONDS + 30
        while time.monotonic() < deadline:
            acq = lab.status.get("acquisition") or {}
            if acq.get("state") == "done":
                break
            assert not lab.crashed(), f"{lab.crashed()} crashed:\n{lab.log(lab.crashed()[0])}"
            time.sleep(0.2)
        assert acq.get("state") == "done", (acq, lab.log("acquisition"))
        time.sleep(1.0)                     # the last batches reach the recorder
        dash = lab.status.get("dashboard") or {}
        assert dash.get("state") in ("ok", "degraded"), dash
    finally:
        rc = lab.close()
    assert rc == 0, "".join(lab.lines[-30:])

    # ---- the recording: the same frames, and the lab's estimates and plans on them
    frames, est, plans, safety, events = [], [], [], [], []
    for _r, name, m, _lt in mcap_io.read_messages([rec], topics=["sensors/frame", "estimate/leg", "plan/trajectory",
                                                                 "safety/leg", "gait/events"]):
        {"sensors/frame": frames, "estimate/leg": est, "plan/trajectory": plans, "safety/leg": safety,
         "gait/events": events}[name].append(m)
    sample = {round(f.t, 6): f for _r, n, f, _lt in mcap_io.read_messages([SAMPLE], topics=["sensors/frame"])}
    assert len(frames) >= 0.95 * n_rows, (len(frames), n_rows)
    for f in frames[::50]:
        s = sample[round(f.t, 6)]
        assert f.knee_deg == pytest.approx(s.knee_deg, abs=1e-6) and f.ankle_deg == pytest.approx(s.ankle_deg, abs=1e-6)
        assert f.accel == pytest.approx(s.accel) and f.force_n == pytest.approx(s.force_n)
        assert f.lidar_valid == s.lidar_valid
    assert len(est) >= 0.9 * len(frames), (len(est), len(frames))
    assert all(math.isfinite(e.thigh_angle_deg) for e in est)
    toe_offs = [e for e in events if e.kind == "toe_off"]
    assert len(toe_offs) >= 3 and all(e.controller == "reactive" for e in toe_offs)
    reactive = [p for p in plans if p.controller == "reactive"]
    assert len(reactive) >= 20, len(reactive)
    assert [s.state for s in safety][:1] == ["walking"] and all(s.state == "walking" for s in safety), safety

    # ---- what the SDK actuators received: units, limits, timing
    z = np.load(log)
    n = len(z["t"])
    assert n >= 0.95 * n_rows
    kl, al = limits_from_config(cfg)
    for j, lim in (("knee", kl), ("ankle", al)):
        out = z[f"{j}_output_rad"]
        assert len(out) == n and np.all(np.isfinite(out))             # one command per tick, never a NaN
        assert set(z[f"{j}_sdk_mode"].tolist()) == {"IMPEDANCE"}
        joint_rad = float(z[f"{j}_sign"]) * out                       # radians after the gear, in the joint's sense
        assert np.all(joint_rad >= lim.lo - 1e-9) and np.all(joint_rad <= lim.hi + 1e-9)
        assert np.allclose(np.degrees(joint_rad), z[f"{j}_deg"], atol=1e-9)   # rad to the SDK, deg in the log
        walking = z["mode"] == list(z["modes"]).index("walking")
        assert np.all(z[f"{j}_k"][walking] >= 0) and np.all(z[f"{j}_k"][walking] <= 1000)
    assert np.allclose(np.diff(z["t"]), 0.001)                         # each command on its own tick
    dt = np.diff(z["wall_s"][500:]) * 1e3
    jitter = np.abs(dt - 1.0)
    print(f"OSL offline lab: {n} ticks; tick interval median {np.median(dt):.3f} ms, jitter p99 "
          f"{np.percentile(jitter, 99):.3f} ms, max {jitter.max():.2f} ms; {len(reactive)} reactive plans, "
          f"{len(est)} estimates")
