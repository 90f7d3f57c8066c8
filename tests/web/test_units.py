"""Pure parts of the dashboard: panel data, spline evaluation, roles, tuning checks, lab state, replay."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from schemas.messages import EstimateLeg, GaitEvent, ParamAck, ParamState, PlanBounds, Status, TruthTrip
from services.common import auth
from services.common.config import registry
from services.common.mcap_io import McapWriter
from services.planning.spline import PiecewiseQuintic
from tests.web import synth
from web.auth import Roles, new_passcode
from web.panels import (OTHER_SLOTS, PATH_SLOTS, hip_series, hip_series_config, interp_nan, joint_series,
                        joint_series_config, place, spline_deg)
from web.recording import Replay
from web.state import LabView
from web.tuning import Tuning, fmt, tunable_groups


def test_interp_nan_gaps_and_ends():
    xs = np.array([0.0, 1.0, 2.0, 3.0])
    ys = np.array([0.0, 10.0, np.nan, 30.0])
    xg = np.array([-0.5, 0.0, 0.5, 1.0, 1.5, 2.5, 3.0, 3.5])
    out = interp_nan(xg, xs, ys)
    assert math.isnan(out[0]) and math.isnan(out[-1]), "nothing outside the samples"
    assert out[1] == 0.0 and out[2] == 5.0 and out[3] == 10.0 and out[6] == 30.0
    assert math.isnan(out[4]) and math.isnan(out[5]), "no line across a NaN sample"
    pl = place(np.array([0.0, 0.1, 0.2, 0.3]), [0.1, 0.3], [7.0, 9.0])
    assert np.isnan(pl[[0, 2]]).all() and pl[1] == 7.0 and pl[3] == 9.0


def test_spline_deg_matches_the_planner_spline():
    msg = synth.spline_of(synth.knee_plan, 0.05, synth.SWING_S)
    t = np.linspace(0.05, synth.SWING_S, 57)
    ref = np.degrees(PiecewiseQuintic.from_msg(msg).eval(t))
    assert np.allclose(spline_deg(msg, t), ref, atol=1e-9)
    assert np.isnan(spline_deg(msg, np.array([0.0, 1.0]))).all(), "NaN outside the knots"


def _swing_view(swing_time: float = 0.2) -> LabView:
    """A LabView fed like the synthetic lab, mid-swing."""
    v = LabView()
    t_off = 10 * synth.PERIOD + synth.STANCE_S
    v.on_event(GaitEvent(t=t_off, kind="toe_off", swing=10, controller="reactive"))
    for t in np.arange(t_off, t_off + swing_time, 0.005):
        _, k, s, th, hh, kn, an = synth.gait(float(t))
        v.on_estimate(EstimateLeg(t=float(t), q=[1, 0, 0, 0], p=[0, 0, 0.9], v=[0, 0, 0], hip=[0, 0, hh],
                                  knee=[0.1, 0, 0.5], ankle=[0.1, 0, 0.1], heel=[0.05, 0, 0.02], toe=[0.2, 0, 0.03],
                                  thigh_angle_deg=th, hip_height_m=hh, cov_diag=[0.0] * 10, phase="swing",
                                  knee_deg=kn, ankle_deg=an))
    s = np.linspace(swing_time, synth.SWING_S, 16)
    kp, ap = np.vectorize(synth.knee_plan), np.vectorize(synth.ankle_plan)
    v.on_bounds(PlanBounds(t=t_off + swing_time, sample_s=s.tolist(), knee=synth.bounds_of(kp, s, swing_time, 8.0),
                           ankle=synth.bounds_of(ap, s, swing_time, 4.0), swing=10,
                           minjerk_knee_deg=kp(s).tolist(), minjerk_ankle_deg=ap(s).tolist()))
    from schemas.messages import PlanTrajectory, PredictHip
    v.on_trajectory(PlanTrajectory(t=t_off + swing_time, swing=10, controller="reactive", status="ok",
                                   knee=synth.spline_of(synth.knee_plan, swing_time, synth.SWING_S),
                                   ankle=synth.spline_of(synth.ankle_plan, swing_time, synth.SWING_S),
                                   solve_ms=2.0, swing_time=swing_time, swing_duration_s=synth.SWING_S))
    hz = np.linspace(swing_time, synth.SWING_S, 20)
    cond = np.round(np.arange(swing_time - 0.09, swing_time + 1e-9, 0.01), 6)
    v.on_predict(PredictHip(t=t_off + swing_time, swing_time=swing_time, horizon_s=hz.tolist(),
                            thigh_angle_deg=(10 + hz).tolist(), thigh_angle_std=[1.0] * 20,
                            hip_height_m=[0.9] * 20, hip_height_std=[0.01] * 20, swing=10, n_conditioning=10,
                            cond_time_s=cond.tolist(), cond_thigh_angle_deg=[5.0] * len(cond),
                            cond_hip_height_m=[0.9] * len(cond)))
    return v


def test_joint_panel_data_has_every_fig4_element():
    v = _swing_view(0.2)
    series, bands = joint_series_config("knee")
    cols = joint_series(v, "knee")
    assert len(cols) == len(series), "one data column per configured series"
    assert len(bands) == PATH_SLOTS + OTHER_SLOTS
    assert len({c.shape for c in cols}) == 1 and np.all(np.diff(cols[0]) > 0), "one increasing x axis"
    finite = [int(np.isfinite(c).sum()) for c in cols[1:]]
    toe_lo, toe_up, heel_lo, heel_up = finite[:4]
    assert toe_lo > 0 and heel_lo > 0 and toe_up > 0 and heel_up == 0
    regions = finite[4:4 + 2 * (PATH_SLOTS + OTHER_SLOTS)]
    assert regions[0] > 0 and regions[1] > 0, "the chosen region (green slot 0)"
    assert regions[2 * PATH_SLOTS] > 0, "the region off the path (red slot 0)"
    planned, minjerk, measured = finite[-3:]
    assert planned > 10 and minjerk > 10 and measured > 10
    x = cols[0]
    meas = cols[-1]
    assert np.nanmax(x[np.isfinite(meas)]) <= 0.2 + 1e-6, "measured only up to now"
    assert np.nanmin(x[np.isfinite(cols[-3])]) >= 0.2 - 1e-6, "the plan starts at the replan time"


def test_hip_panel_marks_the_conditioning_samples():
    v = _swing_view(0.2)
    assert len(hip_series_config("thigh")[0]) == len(hip_series(v, "thigh"))
    x, meas, cond, mean, up, lo = hip_series(v, "thigh")
    assert int(np.isfinite(cond).sum()) == 10
    assert np.isfinite(meas).sum() > 10
    ok = np.isfinite(mean)
    assert ok.sum() > 5 and np.allclose(up[ok] - mean[ok], 2.0) and np.allclose(mean[ok] - lo[ok], 2.0)


def test_empty_view_gives_valid_panels():
    v = LabView()
    for joint in ("knee", "ankle"):
        cols = joint_series(v, joint)
        assert len(cols) == len(joint_series_config(joint)[0]) and cols[0].size > 1
    assert len(hip_series(v, "height")) == 6


def test_swings_traces_trips_and_step_frame():
    v = LabView()
    from schemas.messages import TruthLeg
    base = dict(controller="minjerk", hip=[0, 0, 0.9], knee=[0, 0, 0.5], ankle=[0, 0, 0.1], heel=[0, 0, 0],
                thigh_angle_deg=0, hip_height_m=0.9, knee_deg=0, ankle_deg=0, grf_n=[0, 0, 0])
    v.on_truth(TruthLeg(t=1.0, phase="stance", swing=0, toe=[2.0, 0.1, 0.0], **base))
    v.on_event(GaitEvent(t=1.1, kind="toe_off", swing=1, controller="minjerk"))
    v.on_truth(TruthLeg(t=1.2, phase="swing", swing=1, toe=[2.3, 0.1, 0.01], **base))
    v.on_trip(TruthTrip(t=1.2, swing=1, controller="minjerk", kind="scuff", point="toe", impulse_ns=1.0,
                        position=[2.3, 0.1, 0.0]))
    assert np.allclose(v.trips[-1][1], [0.3, 0.0, 0.0]), "trip drawn in the step frame of the last stance"
    v.on_event(GaitEvent(t=1.5, kind="heel_strike", swing=1, controller="minjerk"))
    v.on_event(GaitEvent(t=2.1, kind="toe_off", swing=2, controller="reactive"))
    assert v.last.index == 1 and v.current.index == 2 and v.swing_count == 2
    assert v.trip_table() == [("minjerk", 1, 1, 1.0), ("reactive", 1, 0, 0.0)]


def test_health_marks_dead_and_stale_services():
    v = LabView()
    now = 1000.0
    st = Status(service="planning", t=1.0, wall_time=now, rate_hz=100, lateness_ms=1, drops=0)
    v.on_status(st, now)
    v.on_status(Status(service="estimation", t=1.0, wall_time=now, rate_hz=1000, lateness_ms=1, drops=0), now)
    v.on_alive("estimation", False, now + 0.1)
    h = v.health(now + 0.5, 1.0)
    assert h["planning"]["level"] == "ok" and h["estimation"]["level"] == "dead"
    assert v.health(now + 1.2, 1.0)["planning"]["level"] == "dead", "stale after runtime.stale_after_s"


def test_roles_passcode_and_lockout():
    clock = [0.0]
    r = Roles("abc", max_failures=2, lockout_s=10, clock=lambda: clock[0])
    assert not r.is_clinician(1)
    assert r.login(1, "nope") == (False, "wrong passcode")
    ok, why = r.login(1, "nope")
    assert not ok and "locked out" in why
    assert not r.login(1, "abc")[0], "locked out even with the right passcode"
    clock[0] = 11.0
    assert r.login(1, "abc")[0] and r.is_clinician(1) and not r.is_clinician(2)
    r.forget(1)
    assert not r.is_clinician(1)
    assert len(new_passcode()) == 19 and new_passcode() != new_passcode()


class _Client:
    def __init__(self, cid):
        self.client_id = cid


def test_tuning_signs_only_clinician_changes_and_shows_the_value_in_force():
    sent = []
    roles = Roles("pc")
    clock = [0.0]
    tu = Tuning(roles, lambda svc, req: sent.append((svc, req)), b"secret", clock=lambda: clock[0])
    groups = tunable_groups()
    assert "estimation" in groups and all(p.tunable for ps in groups.values() for p in ps)
    assert {p.key for ps in groups.values() for p in ps} == {k for k, p in registry().items() if p.tunable}
    # a viewer: refused on the server, nothing published
    assert tu.request(7, "ekf.sigma_lidar_m", 0.02).startswith("refused")
    assert sent == []
    roles.login(8, "pc")
    assert tu.request(8, "ekf.sigma_lidar_m", 0.02) == "sent"
    svc, req = sent[-1]
    assert svc == "estimation" and req.session == "8"
    assert auth.RequestVerifier(b"secret").check(req) == "", "signed with the lab secret"
    # the value in force comes from the service's ParamState, not from what was typed
    tu.on_state(ParamState(service="estimation", values={"ekf.sigma_lidar_m": 0.01},
                           ack=ParamAck(request_id=req.request_id, key=req.key, ok=False, reason="too noisy")))
    assert tu.in_force["ekf.sigma_lidar_m"] == 0.01 and "too noisy" in tu.note["ekf.sigma_lidar_m"]
    # typing is debounced: only the value that rests is sent
    tu.inbox.put(("set", 8, "ekf.sigma_gyro_rps", 0.0))
    tu.inbox.put(("set", 8, "ekf.sigma_gyro_rps", 0.03))
    tu.process()
    clock[0] = 1.0
    tu.process()
    assert [r.value for s, r in sent if r.key == "ekf.sigma_gyro_rps"] == [0.03]


def test_replay_rebuilds_the_view_at_any_time(tmp_path):
    path = tmp_path / "rec.mcap"
    v0 = _swing_view(0.2)
    with McapWriter(path) as w:
        t_off = v0.current.t0
        w.write("swingsafe/sim0/gait/events", GaitEvent(t=t_off, kind="toe_off", swing=10, controller="reactive"),
                int(t_off * 1e9))
        for row in v0.current.rows:
            t = row[0]
            w.write("swingsafe/sim0/estimate/leg", EstimateLeg(
                t=t, q=[1, 0, 0, 0], p=[0, 0, 0.9], v=[0, 0, 0], hip=[0, 0, row[10]], knee=[0, 0, 0.5],
                ankle=[0, 0, 0.1], heel=list(row[1:4]), toe=list(row[4:7]), thigh_angle_deg=row[9],
                hip_height_m=row[10], cov_diag=[0.0] * 10, phase="swing", knee_deg=row[7], ankle_deg=row[8]),
                int(t * 1e9))
    rp = Replay(path)
    assert rp.rig == "sim0" and rp.t0 == pytest.approx(t_off)
    mid = rp.view_at(t_off + 0.1)
    assert mid.current is not None and mid.current.index == 10
    assert mid.estimate.t <= t_off + 0.1 + 1e-9
    assert len(mid.current.rows) < len(rp.view_at(rp.t1).current.rows)


class _Handle:
    def __init__(self, value=None, content=None):
        self.value, self.content, self.pushed = value, content, []

    def on_update(self, cb):
        self.cb = cb

    def __setattr__(self, name, v):
        if name == "value" and "value" in self.__dict__ and v != self.__dict__["value"]:
            self.__dict__.setdefault("pushed", []).append(v)   # what the server sends to the browser
        object.__setattr__(self, name, v)


class _Gui:
    """The part of viser's client GUI API that Tuning.build uses."""

    def __init__(self):
        self.kinds = {}

    def add_folder(self, *a, **k):
        import contextlib
        return contextlib.nullcontext()

    def add_markdown(self, content):
        return _Handle(content=content)

    def _add(self, kind, label, value, **k):
        self.kinds[label] = kind
        return _Handle(value)

    def add_text(self, label, value, **k):
        return self._add("text", label, value)

    def add_checkbox(self, label, value, **k):
        return self._add("checkbox", label, value)

    def add_dropdown(self, label, options, initial_value=None, **k):
        return self._add("dropdown", label, initial_value)

    def add_number(self, label, value, **k):
        return self._add("number", label, value)


class _GuiClient(_Client):
    def __init__(self, cid):
        super().__init__(cid)
        self.gui = _Gui()


def test_tuning_numbers_are_text_fields_parsed_on_the_server():
    sent = []
    roles = Roles("pc")
    roles.login(1, "pc")
    tu = Tuning(roles, lambda svc, req: sent.append(req), b"secret", clock=lambda: 0.0)
    c = _GuiClient(1)
    tu.build(c)
    assert "number" not in c.gui.kinds.values(), "no react-number-format fields (they drop edits after a reset)"
    assert c.gui.kinds["sigma_lidar_m (m)"] == "text" and c.gui.kinds["use_lidar"] == "checkbox"
    assert tu.clients[1].inputs["ekf.sigma_lidar_m"].value == fmt(registry()["ekf.sigma_lidar_m"].default)
    assert tu.request(1, "ekf.sigma_lidar_m", " 0.02 ") == "sent" and sent[-1].value == 0.02
    assert tu.request(1, "gp.horizon_samples", "12") == "sent" and sent[-1].value == 12
    assert tu.request(1, "ekf.sigma_lidar_m", "abc") == "sent" and sent[-1].value == "abc", \
        "what does not parse goes to the service as typed; the service refuses it with its reason"
    assert tu.request(1, "ekf.sigma_lidar_m", "nan") == "sent" and sent[-1].value == "nan", "NaN is not a number on the wire"
    tu.on_state(ParamState(service="estimation", values={"ekf.sigma_lidar_m": 0.02}))
    n = len(sent)
    assert tu.request(1, "ekf.sigma_lidar_m", "0.020") == "unchanged" and len(sent) == n
    assert tu.clients[1].inputs["ekf.sigma_lidar_m"].value == "0.02", "the field shows the value in force"


def test_tuning_never_overwrites_a_field_its_browser_is_editing():
    sent = []
    roles = Roles("pc")
    roles.login(1, "pc")
    clock = [0.0]
    tu = Tuning(roles, lambda svc, req: sent.append(req), b"secret", clock=lambda: clock[0])
    me, other = _GuiClient(1), _GuiClient(2)
    tu.build(me)
    tu.build(other)
    key = "ekf.sigma_lidar_m"
    field, info = tu.clients[1].inputs[key], tu.clients[1].infos[key]
    # the clinician types 0.02 and it rests: sent
    field.value = "0.02"
    tu.inbox.put(("set", 1, key, "0.02"))
    tu.process()
    clock[0] = 0.5
    tu.process()
    req = sent[-1]
    # ... and types on (0.025) before the answer to 0.02 comes back
    field.value = "0.025"
    tu.inbox.put(("set", 1, key, "0.025"))
    clock[0] = 0.6
    tu.process()
    field.pushed.clear()
    tu.on_state(ParamState(service="estimation", values={key: 0.02},
                           ack=ParamAck(request_id=req.request_id, key=key, ok=True, value=0.02)))
    assert field.pushed == [], "the answer to 0.02 must not clobber the 0.025 being typed"
    assert "**0.02**" in info.content, "the in-force line follows at once"
    assert tu.clients[2].inputs[key].value == "0.02", "other browsers show the value in force"
    # the rest of the typing is sent and answered: now the field follows
    clock[0] = 1.1
    tu.process()
    assert sent[-1].value == 0.025
    tu.on_state(ParamState(service="estimation", values={key: 0.025},
                           ack=ParamAck(request_id=sent[-1].request_id, key=key, ok=True, value=0.025)))
    assert field.value == "0.025" and tu.clients[2].inputs[key].value == "0.025"
    # a refused value goes back to the value in force once the typing has rested
    field.value = "5"
    tu.inbox.put(("set", 1, key, "5"))
    clock[0] = 1.2
    tu.process()
    clock[0] = 1.7
    tu.process()
    tu.on_state(ParamState(service="estimation", values={key: 0.025},
                           ack=ParamAck(request_id=sent[-1].request_id, key=key, ok=False, reason="5 is not allowed")))
    assert field.value == "0.025" and "not allowed" in tu.note[key]


def test_a_page_opened_mid_walk_counts_the_first_swing_once_with_its_controller():
    v = LabView()

    def est(t, phase):
        return EstimateLeg(t=t, q=[1, 0, 0, 0], p=[0, 0, 0.9], v=[0, 0, 0], hip=[0, 0, 0.9], knee=[0, 0, 0.5],
                           ankle=[0, 0, 0.1], heel=[0, 0, 0.02], toe=[0.2, 0, 0.03], thigh_angle_deg=0,
                           hip_height_m=0.9, cov_diag=[0.0] * 10, phase=phase, knee_deg=0, ankle_deg=0)
    v.on_estimate(est(10.00, "stance"))
    v.on_estimate(est(10.01, "swing"))          # the estimator's phase starts a swing: no event seen yet
    v.on_event(GaitEvent(t=10.005, kind="toe_off", swing=7, controller="reactive"))   # its toe-off arrives late
    assert v.swing_count == 1 and v.current.index == 7 and v.current.controller == "reactive"
    assert v.trip_table() == [("reactive", 1, 0, 0.0)], "no phantom controller 'none'"
    v.on_event(GaitEvent(t=10.4, kind="heel_strike", swing=7, controller="reactive"))
    v.on_event(GaitEvent(t=11.0, kind="toe_off", swing=8, controller="minjerk"))
    assert v.swing_count == 2 and v.last.index == 7 and v.current.index == 8


def test_truth_ghost_changes_step_frame_when_the_estimator_does():
    from schemas.messages import TruthLeg
    v = LabView()
    base = dict(controller="minjerk", hip=[0, 0, 0.9], knee=[0, 0, 0.5], ankle=[0, 0, 0.1], heel=[0, 0, 0],
                thigh_angle_deg=0, hip_height_m=0.9, knee_deg=0, ankle_deg=0, grf_n=[0, 0, 0])

    def est(t, phase, toe_x):
        return EstimateLeg(t=t, q=[1, 0, 0, 0], p=[0, 0, 0.9], v=[0, 0, 0], hip=[0, 0, 0.9], knee=[0, 0, 0.5],
                           ankle=[0, 0, 0.1], heel=[toe_x - 0.2, 0, 0.0], toe=[toe_x, 0, 0.0], thigh_angle_deg=0,
                           hip_height_m=0.9, cov_diag=[0.0] * 10, phase=phase)
    v.on_estimate(est(1.0, "stance", 0.01))
    v.on_truth(TruthLeg(t=1.0, phase="stance", swing=0, toe=[5.0, 0.0, 0.0], **base))
    assert np.allclose(v.truth_anchor, [5.0, 0.0])
    # heel strike of the next step, 0.7 m on: the estimator still draws in the old frame (its toe at x = 0.7)
    v.on_estimate(est(2.0, "stance", 0.70))
    v.on_truth(TruthLeg(t=2.0, phase="stance", swing=1, toe=[5.7, 0.0, 0.0], **base))
    assert np.allclose(v.truth_anchor, [5.0, 0.0]), "the ghost keeps the estimator's frame until it re-anchors"
    assert np.allclose(v.truth_in_step_frame([5.7, 0.0, 0.0])[:2], [0.7, 0.0])
    # the estimator anchors (its stance toe at the origin): the ghost follows
    v.on_estimate(est(2.2, "stance", 0.0))
    v.on_truth(TruthLeg(t=2.2, phase="stance", swing=1, toe=[5.7, 0.0, 0.0], **base))
    assert np.allclose(v.truth_anchor, [5.7, 0.0])


def test_a_page_opened_mid_swing_takes_the_controller_from_the_landing():
    v = LabView()
    e = EstimateLeg(t=10.2, q=[1, 0, 0, 0], p=[0, 0, 0.9], v=[0, 0, 0], hip=[0, 0, 0.9], knee=[0, 0, 0.5],
                    ankle=[0, 0, 0.1], heel=[0, 0, 0.02], toe=[0.2, 0, 0.03], thigh_angle_deg=0, hip_height_m=0.9,
                    cov_diag=[0.0] * 10, phase="swing")
    v.on_estimate(e)                                             # mid-swing, nothing else known yet
    v.on_event(GaitEvent(t=10.4, kind="heel_strike", swing=7, controller="minjerk"))
    assert v.trip_table() == [("minjerk", 1, 0, 0.0)] and v.swing_count == 1


def test_tuning_escapes_what_browsers_and_services_say():
    """viser renders markdown with raw HTML: a typed value or a service's reason must not become markup
    in another clinician's page."""
    sent = []
    roles = Roles("pc")
    roles.login(1, "pc")
    tu = Tuning(roles, lambda svc, req: sent.append(req), b"secret", clock=lambda: 0.0)
    me, other = _GuiClient(1), _GuiClient(2)
    tu.build(me)
    tu.build(other)
    key = "ekf.sigma_lidar_m"
    evil = "<img src=x onerror=alert(1)>"
    assert tu.request(1, key, evil) == "sent"
    assert "<img" not in tu.clients[1].result.content
    tu.on_state(ParamState(service="estimation", values={key: 0.01},
                           ack=ParamAck(request_id=sent[-1].request_id, key=key, ok=False,
                                        reason=f"{key}: {evil!r} is not allowed")))
    for cid in (1, 2):
        assert "<img" not in tu.clients[cid].infos[key].content and "&lt;img" in tu.clients[cid].infos[key].content
