"""Plan one swing against a hip drop with the reactive planner, and compare with minimum jerk.

The planner (paper section II-C) replans at 100 Hz from the hip forecast: IK bounds for toe and
heel (eqs. 27-28), regions and Dijkstra (Fig. 4, eq. 29) and a spline QP for ankle and knee
(eqs. 30-47).  Here the joints follow each plan perfectly and the forecast is the true hip, so
the only question is the plan itself: does the foot clear the ground when the hip drops?

    python examples/01_plan_one_swing.py
"""
import math

from services.planning.planner import PlannerParams, SwingPlanner
from services.planning.scenarios import follow, synthetic_swing


def main() -> dict:
    # a 6 cm hip drop, as a trip elicitation would cause, early in a 0.4 s swing
    swing = synthetic_swing(drop_m=0.06, drop_onset_s=0.05, drop_len_s=0.25, duration_s=0.40)
    out = {}
    for mode in ("alternating", "joint"):       # the paper's alternation, and both joints in one SQP
        planner = SwingPlanner(params=PlannerParams(mode=mode))
        baseline = follow(planner, swing, reactive=False)   # the minimum-jerk plan from toe-off, unchanged
        reactive = follow(planner, swing)
        out[mode] = {"minjerk_clearance_m": baseline.min_clearance_m,
                     "reactive_clearance_m": reactive.min_clearance_m,
                     "peak_knee_deg": math.degrees(max(reactive.knee)),
                     "statuses": sorted(set(reactive.statuses))}
        print(f"{mode:12s} lowest toe/heel: minimum jerk {baseline.min_clearance_m * 100:+.1f} cm, "
              f"reactive {reactive.min_clearance_m * 100:+.1f} cm (peak knee {out[mode]['peak_knee_deg']:.0f} deg, "
              f"plan statuses {out[mode]['statuses']})")
    return out


if __name__ == "__main__":
    main()
