"""Configuration keys of the planning service: minimum-jerk baseline, command limits, reactive planner.

Joint limits (``planner.limits.*``) are enforced by :class:`services.planning.safety.CommandLimiter`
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
    Param("minjerk.knee_final_deg", 2.0, "deg", "knee angle at heel strike (target landing angle)", -5.0, 20.0, service="planning"),
    Param("minjerk.ankle_peak_deg", 2.0, "deg", "ankle dorsiflexion peak in swing", -10.0, 20.0, service="planning"),
    Param("minjerk.ankle_peak_frac", 0.50, "", "time of the ankle peak, fraction of swing", 0.1, 0.9, service="planning"),
    Param("minjerk.ankle_final_deg", -5.0, "deg", "ankle angle at heel strike (plantarflexion negative)", -20.0, 10.0, service="planning"),
    # command limits, applied to every command (safety.py)
    Param("planner.limits.knee_min_deg", 0.0, "deg", "knee range of motion, lower end", -10.0, 30.0, service="planning"),
    Param("planner.limits.knee_max_deg", 120.0, "deg", "knee range of motion, upper end", 60.0, 140.0, service="planning"),
    Param("planner.limits.knee_vel_dps", 600.0, "deg/s", "knee velocity limit", 50.0, 1000.0, service="planning"),
    Param("planner.limits.ankle_min_deg", -30.0, "deg", "ankle range of motion, plantarflexion end", -45.0, -5.0, service="planning"),
    Param("planner.limits.ankle_max_deg", 25.0, "deg", "ankle range of motion, dorsiflexion end", 5.0, 40.0, service="planning"),
    Param("planner.limits.ankle_vel_dps", 400.0, "deg/s", "ankle velocity limit", 50.0, 800.0, service="planning"),
]
