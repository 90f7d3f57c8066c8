"""Configuration keys of the planning service: minimum-jerk baseline, command limits, reactive planner.

Joint limits (``planner.limits.*``) are enforced by :class:`services.common.safety.CommandLimiter`
on every command the rig applies.  Their defaults are plausible for a powered knee-and-ankle
prosthesis like the paper's (Thatte 2019): the knee's range of motion 0–120° flexion and the
ankle's −30° plantarflexion to +25° dorsiflexion cover level-ground swing (peak knee flexion
≈ 65°, ankle −5…+10°) with margin; 600 °/s at the knee and 400 °/s at the ankle are above the
≈ 400 °/s knee and ≈ 250 °/s ankle peaks of normal swing, and below typical drive-train limits.
"""
from services.common.config import Param

PARAMS = [
    # minimum-jerk baseline (NOTES.md, thesis parameters)
    Param("minjerk.swing_fraction", 0.6, "", "swing duration as a fraction of the previous stance", 0.3, 1.0, service="planning"),
    Param("minjerk.default_swing_s", 0.40, "s", "swing duration before any stance has been measured", 0.2, 0.8, service="planning"),
    Param("minjerk.min_swing_s", 0.20, "s", "shortest planned swing", 0.1, 0.5, service="planning"),
    Param("minjerk.max_swing_s", 0.80, "s", "longest planned swing", 0.3, 1.5, service="planning"),
    Param("minjerk.knee_peak_deg", 65.0, "deg", "knee flexion peak in swing", 20.0, 90.0, service="planning"),
    Param("minjerk.knee_peak_frac", 0.25, "", "time of the knee peak, fraction of swing", 0.1, 0.7, service="planning"),
    Param("minjerk.knee_hold_frac", 0.0, "", "the knee stays at its peak for this fraction of swing before it extends "
          "(0: it extends at once, the thesis; a user whose thigh comes forward late needs it later, issue 22)",
          0.0, 0.5, service="planning"),
    Param("minjerk.knee_final_deg", 2.0, "deg", "knee angle at heel strike (target landing angle)", -5.0, 20.0, service="planning"),
    Param("minjerk.ankle_peak_deg", 2.0, "deg", "ankle dorsiflexion peak in swing", -10.0, 20.0, service="planning"),
    Param("minjerk.ankle_peak_frac", 0.50, "", "time of the ankle peak, fraction of swing", 0.1, 0.9, service="planning"),
    Param("minjerk.min_segment_s", 0.03, "s", "a via point (peak) closer than this to the start is skipped: "
          "reaching it would need huge accelerations", 0.005, 0.1, service="planning"),
    Param("minjerk.ankle_final_deg", -5.0, "deg", "ankle angle at heel strike (plantarflexion negative)", -20.0, 10.0, service="planning"),
    # command limits, applied to every command (safety.py)
    Param("planner.limits.knee_min_deg", 0.0, "deg", "knee range of motion, lower end", -10.0, 30.0, service="planning"),
    Param("planner.limits.knee_max_deg", 120.0, "deg", "knee range of motion, upper end", 60.0, 140.0, service="planning"),
    Param("planner.limits.knee_vel_dps", 600.0, "deg/s", "knee velocity limit", 50.0, 1000.0, service="planning"),
    Param("planner.limits.ankle_min_deg", -30.0, "deg", "ankle range of motion, plantarflexion end", -45.0, -5.0, service="planning"),
    Param("planner.limits.ankle_max_deg", 25.0, "deg", "ankle range of motion, dorsiflexion end", 5.0, 40.0, service="planning"),
    Param("planner.limits.ankle_vel_dps", 400.0, "deg/s", "ankle velocity limit", 50.0, 800.0, service="planning"),
    # reactive planner (planner.py); live-tunable keys are applied from the next cycle
    Param("planner.mode", "alternating", "", "alternating: the paper (ankle, then knee); joint: both joints in one SQP",
          choices=("alternating", "joint"), tunable=True, service="planning"),
    Param("planner.kernel", "compiled", "", "the IK bounds (eqs. 27-29): the compiled kernel (numba) or the numpy "
          "reference it is tested against (issue 23)", choices=("compiled", "reference"), service="planning"),
    Param("planner.n_samples", 20, "", "sample times over the remaining swing (bounds and velocity limits)", 6, 60,
          service="planning"),
    Param("planner.ground_fraction", 0.5, "", "toe/heel ground constraints over this share of the remaining swing",
          0.1, 1.0, service="planning"),
    Param("planner.buffer_deg", 5.0, "deg", "eq. 29 buffer amplitude on region bounds", 0.0, 15.0,
          tunable=True, service="planning"),
    Param("planner.jerk_weight", 1e-7, "", "w of eq. 34 (dimensionless: jerk scaled by the swing duration cubed)",
          0.0, 1.0, tunable=True, service="planning"),
    Param("planner.angle_reference", "minjerk", "",
          "angle cost about 0 (the paper) or about the minimum-jerk baseline (normal walking stays normal)",
          choices=("zero", "minjerk"), tunable=True, service="planning"),
    Param("planner.region_volume_weight", 1.0, "", "weight of region volume (rad·s) against mean squared angle (rad²)",
          0.0, 100.0, service="planning"),
    Param("planner.soft_fallback", True, "", "when the hard QP is infeasible, solve with penalised slack (status soft)",
          tunable=True, service="planning"),
    Param("planner.uncertainty_margin", "off", "",
          "clearance margin k·σ_z from the forecast std; auto: on in joint mode (off by default: closed loop "
          "it gave joint mode more trips and more soft solves, the margin squeezing the feasible set)",
          choices=("auto", "on", "off"), tunable=True, service="planning"),
    Param("planner.uncertainty_k", 1.0, "", "k of the uncertainty margin", 0.0, 5.0, tunable=True, service="planning"),
    Param("planner.clearance_buffer_m", 0.01, "m", "joint mode: required toe/heel clearance (eq. 29 sine profile)",
          0.0, 0.08, tunable=True, service="planning"),
    Param("planner.alternating_clearance_m", 0.015, "m",
          "alternating mode: required toe/heel clearance on the IK bounds (eq. 29 sine profile; 0 = the paper)",
          0.0, 0.08, tunable=True, service="planning"),
    Param("planner.clearance_ramp_s", 0.03, "s",
          "profile of the required clearance: 0 = eq. 29's half sine over the remaining swing; > 0 = full "
          "clearance this soon after now, held", 0.0, 0.2, tunable=True, service="planning"),
    Param("planner.min_horizon_s", 0.04, "s", "below this remaining swing time the last plan is held", 0.01, 0.2,
          service="planning"),
    Param("planner.sqp_iters", 3, "", "joint mode: SQP iterations at most", 1, 10, service="planning"),
    Param("planner.sqp_tol_m", 0.002, "m", "joint mode: an SQP iterate is accepted once the true (nonlinear) "
          "toe/heel clearance is within this of the required one", 1e-4, 0.02, service="planning"),
    Param("planner.trust_region_deg", 30.0, "deg", "joint mode: SQP step bound per sample", 5.0, 90.0,
          service="planning"),
    Param("planner.initial_state", "plan", "",
          "QP start state: plan (the command in force, C² across replans; the PD drive keeps its tracking error) "
          "or measured (the paper: encoders every replan, which resets the drive's lag)",
          choices=("plan", "measured"), tunable=True, service="planning"),
    Param("planner.reseed_deg", 10.0, "deg", "initial_state=plan: re-seed from the encoders beyond this deviation",
          1.0, 45.0, tunable=True, service="planning"),
    Param("planner.hip_persistence", True, "",
          "plan against min(forecast, GP prior + current deviation): a lowered hip is assumed to stay low "
          "(the GP, trained on normal walking, reverts it within ~60 ms)", tunable=True, service="planning"),
    Param("planner.drop_extrapolation_s", 0.05, "s",
          "hip_persistence: a hip still falling below its prior keeps falling at its rate for this long (0: off)",
          0.0, 0.2, tunable=True, service="planning"),
    Param("planner.heel_first_frac", 0.7, "",
          "from this fraction of the planned swing on, keep the foot pitch ≥ heel_first_pitch_deg so a landing "
          "is on the heel (0: off)", 0.0, 1.0, tunable=True, service="planning"),
    Param("planner.heel_first_pitch_deg", 2.0, "deg", "heel-first: least foot pitch (toe above heel)", -10.0, 20.0,
          tunable=True, service="planning"),
    # planning node
    Param("planner.rate_hz", 100.0, "Hz", "replanning rate in swing, in rig time", 20.0, 500.0, service="planning"),
    Param("planner.pose_max_age_s", 0.020, "s", "a pose older than this (rig time) triggers the min-jerk fallback",
          0.002, 0.2, service="planning"),
    Param("planner.forecast_max_age_s", 0.05, "s", "a hip forecast older than this is not used", 0.01, 0.5,
          service="planning"),
    Param("planner.await_forecast", True, "", "a reactive cycle waits for the forecast conditioned on its tick's pose "
          "(one prediction step, a few ms; the next pose batch ends the wait) instead of planning on the previous "
          "one, 10 ms older (and none at all on a swing's first cycle)", service="planning"),
    Param("planner.forecast_wait_ms", 4.0, "ms", "how long (wall clock) a reactive cycle waits for its tick's forecast "
          "before it plans on the newest one there is and says so (PlanTrajectory.forecast_age_s, the heartbeat's "
          "forecast_waits_timed_out); 0: no bound, the next pose batch ends the wait (issue 23)", 0.0, 10.0,
          tunable=True, service="planning"),
    Param("planner.pose_source", "estimate", "", "estimate/leg, or truth/leg as a stand-in (sim only)",
          choices=("estimate", "truth"), service="planning"),
    Param("planner.swing_duration", "recent_swings", "",
          "reactive swings: stance_fraction (the thesis rule, as the baseline) or recent_swings (median of recent "
          "heel-strike swings: a trip lengthens the next stance, so the rule plans the next swing too long)",
          choices=("stance_fraction", "recent_swings"), service="planning"),
    Param("planner.duration_history", 5, "", "swings in the recent_swings median", 3, 50, service="planning"),
    Param("planner.publish_bounds", True, "", "publish plan/bounds for the dashboard", service="planning"),
]
