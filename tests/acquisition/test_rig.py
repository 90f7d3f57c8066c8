"""The rig: truth trip detector on constructed cases, planted stance, determinism."""
from __future__ import annotations

import numpy as np
import pytest

from services.acquisition.calibrate_trips import MinJerkDriver
from services.acquisition.gait_model import GaitModel
from services.acquisition.node import build_rig
from services.acquisition.rig import RigParams, RigSimulator
from services.acquisition.trip_elicitation import ElicitationParams, TripElicitation
from services.common.config import Config


def _run(rig, seconds, drive=None):
    drive = drive or MinJerkDriver(rig)
    events, trips, log = [], [], []
    for _ in range(int(seconds * 1000)):
        rig.step(drive)
        ev, tr = rig.drain()
        events += ev
        trips += tr
        log.append((rig.t, rig.phase, rig.swing_index, {k: np.array(v) for k, v in rig.points.items()},
                    rig.knee, rig.ankle))
    return events, trips, log


def _rig(drop: ElicitationParams | None = None, seed=5, **rig_kw):
    elic = TripElicitation(drop, rng=np.random.default_rng(0)) if drop else None
    return RigSimulator(GaitModel(rng=np.random.default_rng(seed)), RigParams(**rig_kw), elicitation=elic, seed=seed)


def _fixed_drop(depth, onset, hold, recovery=0.05):
    return ElicitationParams(depth_mean_m=depth, depth_sd_m=0.0, depth_max_m=0.2, onset_frac=(onset, onset),
                             fall_s=(0.05, 0.05), hold_frac=(hold, hold), recovery_s=(recovery, recovery))


def test_clear_swings_have_no_trip():
    rig = _rig()
    events, trips, _ = _run(rig, 2.4)
    rig.close()
    kinds = [e.kind for e in events]
    assert kinds.count("toe_off") >= 2 and kinds.count("heel_strike") >= 2
    assert "toe_strike" not in kinds
    assert trips == []


def test_forced_mid_swing_contact_is_a_scuff_with_impulse():
    # A deep, short drop in mid-swing pushes the toe into the ground and lifts it again;
    # catches are disabled so every contact before the landing window is a scuff.
    rig = _rig(_fixed_drop(0.06, onset=0.30, hold=0.02), catch_s=0.5)
    events, trips, log = _run(rig, 2.4)
    rig.close()
    assert trips, "a 6 cm hip drop in mid-swing must scrape the toe"
    toe_offs = {e.swing: e.t for e in events if e.kind == "toe_off"}
    landings = {e.swing: e.t for e in events if e.kind in ("heel_strike", "toe_strike")}
    for tr in trips:
        assert tr.kind == "scuff" and tr.point == "toe" and tr.impulse_ns > 0
        assert toe_offs[tr.swing] < tr.t < landings[tr.swing]
        assert abs(tr.position[2]) < 0.01
    assert {tr.swing for tr in trips} == set(landings)      # every swing of this run was forced


def test_foot_stuck_in_swing_is_a_toe_strike_with_flexed_knee():
    # The hip stays down from mid-swing on: the toe catches and the swing ends on it.
    rig = _rig(_fixed_drop(0.07, onset=0.30, hold=1.0))
    events, trips, log = _run(rig, 1.4)
    rig.close()
    strikes = [tr for tr in trips if tr.kind == "toe_strike"]
    assert strikes and strikes[0].swing == 1 and strikes[0].point == "toe"
    landing = [e for e in events if e.swing == 1 and e.kind in ("heel_strike", "toe_strike")]
    assert landing[0].kind == "toe_strike"
    knee_at = {round(t, 3): k for t, _, _, _, k, _ in log}
    assert np.degrees(knee_at[round(landing[0].t, 3)]) > 15.0
    # Even after a catch the stance that follows keeps the joints in their range of motion.
    stance = [(k, a) for _, ph, _, _, k, a in log if ph == "stance"]
    k, a = np.degrees(np.array(stance)).T
    assert k.min() >= 0.0 and k.max() <= 121.0 and a.min() >= -30.0 - 1e-9 and a.max() <= 25.0 + 1e-9


def test_stance_foot_does_not_slide_or_sink():
    rig = _rig(seed=8)
    events, _, log = _run(rig, 3.5)
    rig.close()
    t = np.array([x[0] for x in log])
    stance = np.array([x[1] == "stance" for x in log])
    heel = np.array([x[3]["heel"] for x in log])
    toe = np.array([x[3]["toe"] for x in log])
    anchors = [e.t for e in events if e.kind == "stance_anchor"]
    offs = [e.t for e in events if e.kind == "toe_off"]
    lands = [e.t for e in events if e.kind in ("heel_strike", "toe_strike")]
    checked = 0
    for a in anchors:
        later = [o for o in offs if o > a]
        if not later:
            continue
        sel = (t >= a) & (t < later[0]) & stance
        # From foot flat to toe-off the toe is the fixed point of the foot.
        assert np.ptp(toe[sel], axis=0).max() < 1e-3
        before = [l for l in lands if l < a]
        if before:
            sel_h = (t >= before[-1]) & (t < a) & stance
            assert np.ptp(heel[sel_h], axis=0).max() < 1e-3     # heel rocker: the heel stays put
        checked += 1
    assert checked >= 2
    assert heel[stance, 2].min() > -1e-6 and toe[stance, 2].min() > -1e-6
    # In swing pybullet contact is soft, but the foot never sinks by more than a few mm.
    assert min(heel[:, 2].min(), toe[:, 2].min()) > -0.005


def _summary(cfg, seconds=2.0):
    rig = build_rig(cfg)
    events, trips, log = _run(rig, seconds)
    rig.close()
    return (dict(rig.counts), [(e.t, e.kind, e.controller) for e in events],
            np.array([x[3]["toe"] for x in log]), np.array([x[4] for x in log]))


def test_same_seed_same_run_and_another_seed_differs():
    cfg = Config()
    cfg.update({"rig.seed": 21, "trip.enabled": True, "rig.controller": "ab"})
    a, b = _summary(cfg), _summary(cfg)
    assert a[0] == b[0] and a[1] == b[1]
    assert np.array_equal(a[2], b[2]) and np.array_equal(a[3], b[3])
    cfg.set("rig.seed", 22)
    c = _summary(cfg)
    assert not np.array_equal(a[3], c[3])


def test_ab_controller_is_drawn_per_swing_in_stance():
    cfg = Config()
    cfg.update({"rig.seed": 3, "rig.controller": "ab"})
    rig = build_rig(cfg)
    seen = []
    for _ in range(20):
        seen.append(rig._draw_controller())
    rig.close()
    assert set(seen) == {"minjerk", "reactive"}
    with pytest.raises(ValueError):
        RigSimulator(GaitModel(), RigParams(controller="bogus"))


def test_actuator_torque_and_velocity_limits():
    tq = RigSimulator._torque
    assert tq(500.0, 0.0, 120.0, 12.0) == 120.0 and tq(-500.0, 0.0, 120.0, 12.0) == -120.0
    # Past the velocity limit the drive can only brake.
    assert tq(50.0, 13.0, 120.0, 12.0) == 0.0 and tq(-50.0, 13.0, 120.0, 12.0) == -50.0
    assert tq(-50.0, -13.0, 120.0, 12.0) == 0.0 and tq(50.0, -13.0, 120.0, 12.0) == 50.0


def test_commanded_hyperextension_stops_at_the_range_limit():
    # A command far outside the range is clamped by the limiter; the hard stop holds the rest.
    rig = _rig(seed=2)
    _, _, log = _run(rig, 1.2, drive=lambda st: (-1.0, -20.0, 1.5, 20.0))
    rig.close()
    swing = [(k, a) for _, ph, _, _, k, a in log if ph == "swing"]
    k, a = np.degrees(np.array(swing)).T
    assert k.min() > -2.5 and a.max() < 27.5
    assert rig.limiter.n_clamped == rig.limiter.n_commands > 50
