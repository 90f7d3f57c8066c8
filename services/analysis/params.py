"""Configuration keys of the analysis (``swingsafe analyze``) and of ``swingsafe experiment``.

Trip classification without truth (a real session, no ``truth/trips``): a swing is a trip when
its GRF integral exceeds ``analysis.scuff_grf_integral_ns`` (toe scuff, paper Fig. 7), or its
landing knee angle exceeds ``analysis.toe_strike_knee_deg`` (premature toe landing, Fig. 6; the
target landing angle is 2°), or the gait event that ends it is a ``toe_strike``.
"""
from services.common.config import Param

_S = "analysis"

PARAMS = [
    # counterfactual replay (paper III: true hip trajectory, desired joint trajectory followed perfectly)
    Param("analysis.cf_tolerance_m", 0.001, "m", "counterfactual: toe or heel lower than this below the ground "
          "counts as a ground contact", 0.0, 0.05, service=_S),
    Param("analysis.cf_start_frac", 0.05, "", "counterfactual: check from this fraction of the planned swing "
          "(the foot has just left the ground at toe-off)", 0.0, 0.5, service=_S),
    Param("analysis.cf_end_frac", 0.75, "", "counterfactual: the landing phase starts at this fraction of the "
          "planned swing (as rig.landing_window_frac for the truth detector); before it any contact is a trip, "
          "after it only a toe-first landing", 0.5, 1.0, service=_S),
    Param("analysis.cf_step_s", 0.002, "s", "counterfactual: time step of the replay", 0.0005, 0.02, service=_S),
    # trip classification without truth
    Param("analysis.scuff_grf_integral_ns", 4.0, "N·s", "a swing whose ∫|GRF| dt exceeds this scuffed "
          "(used only without truth/trips)", 0.1, 200.0, service=_S),
    Param("analysis.toe_strike_knee_deg", 15.0, "deg", "a landing knee flexion above this is a toe strike "
          "(used only without truth/trips)", 3.0, 60.0, service=_S),
    Param("analysis.grf_source", "auto", "", "swing GRF integral from the load cell (sensors/load), the "
          "truth (truth/leg grf_n), or auto (load cell if recorded, else truth)",
          choices=("auto", "load", "truth"), service=_S),
    Param("analysis.grf_end_margin_s", 0.0, "s", "leave this much before the landing out of the swing GRF "
          "integral (landing impact)", 0.0, 0.1, service=_S),
    # figures
    Param("analysis.kde_bandwidth", 0.0, "", "KDE bandwidth factor for Figs 6-7 (0 = Scott's rule)", 0.0, 5.0,
          service=_S),
    Param("analysis.reestimate_max_recordings", 2, "", "estimation RMSE (with and without LIDAR) over at most this many "
          "recordings with truth, the first ones (0 = all): the offline EKF costs ~0.3 s of CPU per simulated s",
          0, 1000, service=_S),
    Param("analysis.reestimate", True, "", "re-run the EKF without the LIDAR for "
          "estimation.heel_toe_rmse_mm_no_lidar (needs services.estimation.offline)", service=_S),
    # experiment protocol (paper II-D)
    Param("analysis.experiment.training_min", 3.0, "min", "experiment stage 1: minimum-jerk training walk",
          0.05, 30.0, service=_S),
    Param("analysis.experiment.trials", 10, "", "experiment stage 3: number of trip-elicitation trials",
          1, 50, service=_S),
    Param("analysis.experiment.trial_min", 1.0, "min", "experiment stage 3: duration of each trial",
          0.05, 10.0, service=_S),
    Param("analysis.experiment.workers", 2, "", "trials simulated in parallel processes (each trial has its own "
          "seed, so the recordings do not depend on this)", 1, 16, service=_S),
    Param("analysis.experiment.min_clean_swings", 40, "", "experiment stage 1: the GP needs at least this many "
          "untripped training swings; with fewer the walk is lengthened (issue 22)", 0, 10000, service=_S),
    Param("analysis.experiment.training_max_factor", 2.0, "", "the training walk is lengthened to at most this "
          "multiple of training_min; a shortfall after that is reported with its reason", 1.0, 10.0, service=_S),
    Param("analysis.experiment.calibrate_depth", "auto", "", "choose the elicitation depth per user so the (tuned) "
          "baseline trips on 40-50% of elicited swings (issue 22): auto = when a user-gait CSV is given",
          choices=("auto", "on", "off"), service=_S),
    Param("analysis.experiment.calibrate_min", 1.0, "min", "rig minutes per depth tried by the calibration",
          0.1, 10.0, service=_S),
    Param("analysis.experiment.ladder_swings", 60, "", "the trip ladder (services/analysis/ladder.py) over the first "
          "this many elicited swings of the trials (0 = none; about 0.4 s of CPU per swing)", 0, 100000, service=_S),
    Param("analysis.experiment.normal_min", 0.0, "min", "optional normal-walking (no elicitation) session "
          "with the random controller, for Fig. 5's normal column (0 = skip)", 0.0, 10.0, service=_S),
]
