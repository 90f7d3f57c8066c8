"""Replay the recorded planner cycles and say where they differ beyond what piqp guarantees.

:func:`check_case` replays one case of ``data/plan_cycles.npz`` (:mod:`tests.planning.plan_fixture`)
*forced*: before each cycle the planner carries the recorded plans of the cycle before, so a cycle
sees only recorded inputs.  It returns a list of failures (empty: the planner agrees):

* **each QP** the cycle solved meets piqp's own optimality conditions, recomputed here on the
  problem as built (:func:`tests.planning.qp_tolerance.residuals`, within
  :data:`RESIDUAL_SLACK` × piqp's thresholds: piqp evaluates them on its equilibrated problem);
* **discrete outcomes** — status, QP count, the regions and the Dijkstra path — equal the
  recording exactly, except at a cycle named in :data:`TIES`, where the replay must show that
  piqp's accept/reject was at its threshold (:func:`~tests.planning.qp_tolerance.at_tie`);
* **continuous outcomes** — knots and τ-coefficients (eqs. 30–33), IK roots and intervals
  (eqs. 27–28), buffered bounds (eq. 29), the predicted clearance and SQP violation — equal the
  recording within ``tol`` = 2 Σᵢ rᵢ over the cycle's accepted QPs, rᵢ the distance bound (*) of
  :mod:`~tests.planning.qp_tolerance`.  Why a sum: the recording and the replay are each an
  ε-solution (2 rᵢ apart at most for the same problem), and a later QP of the cycle (the knee after
  the ankle in alternating mode, the next SQP iterate in joint mode) sees an earlier solution as
  data; its solution moves with that data at most one for one (the bounds of eq. 27 are angles of
  the other joint plus constants; the SQP linearisation moves with its point), so the errors add.
  Heights (clearance, SQP violation) are in metres: × :data:`METRES_PER_RAD` (a toe or heel moves
  by at most the leg's length per radian).  Fields that no solve touches (sample times; knots; a
  cycle without a QP) agree to round-off, :data:`ROUND_OFF`.
"""
from __future__ import annotations

import numpy as np

from tests.planning.plan_fixture import STATUS, replay, replay_cases
from tests.planning.qp_tolerance import Capture, at_tie, distance_bound, residuals

ROUND_OFF = 1e-9            # rad, s, m: arithmetic on recorded inputs (IK's arcsin near ±1 amplifies ulps)
RESIDUAL_SLACK = 2.0
METRES_PER_RAD = 1.0

# Cycles whose recorded solve was at piqp's threshold: another build may decide the other way.
TIES = {
    ("alt_n12_no_bounds", 14): "the ankle's soft QP: accepted at 0.96 × piqp's duality-gap threshold on the "
                               "recording's build; the plain build stalls at 3.5 × it until the iteration limit, "
                               "and the cycle reuses the plan in force",
}

DISCRETE = ("regions", "path")


def _recorded_knots(v: np.ndarray) -> int:
    return (v.size - 1) // 7 + 1


def check_case(index: dict, arrays: dict, name: str) -> list[str]:
    """Failures of one recorded case replayed on the planner as it is now (see the module docstring)."""
    entry = index[name]
    sp = replay(entry["setup"])
    cap = Capture(sp._pool)
    fails: list[str] = []
    ties_here = 0
    for item in replay_cases(index, arrays, name, forced=True, planner=sp):
        if not isinstance(item, tuple):
            break                   # the planner, after the last cycle
        c, got, rec = item
        solves = cap.take()         # this cycle's solves (the generator runs one cycle at a time)
        where = f"{name} cycle {c}"
        for s in solves:
            if s.solved:
                r, th = residuals(s), s.thresholds()
                for k in ("primal_res", "dual_res"):
                    if not r[k] <= RESIDUAL_SLACK * th[k]:
                        fails.append(f"{where}: {k} {r[k]:.3g} above piqp's threshold {th[k]:.3g}")
                if r["multipliers_min"] < 0:
                    fails.append(f"{where}: a negative inequality multiplier ({r['multipliers_min']:.3g})")
        st_g, st_r = STATUS[int(got["scalars"][0])], STATUS[int(rec["scalars"][0])]
        nq_g, nq_r = int(got["scalars"][1]), int(rec["scalars"][1])
        if (st_g, nq_g) != (st_r, nq_r):
            if (name, c) not in TIES:
                fails.append(f"{where}: status {st_g} with {nq_g} QPs, recorded {st_r} with {nq_r}")
                continue
            if not any(at_tie(s) for s in solves):
                fails.append(f"{where}: named a tie, but no solve of the replay is at piqp's threshold")
            ties_here += 1
            continue                # a tie decided the other way: its plan is another branch's
        if sorted(got) != sorted(rec):
            fails.append(f"{where}: fields {sorted(got)}, recorded {sorted(rec)}")
            continue
        tol = max(2.0 * sum(distance_bound(s) for s in solves if s.solved), ROUND_OFF)
        for key in sorted(rec):
            g, w = np.asarray(got[key], float), np.asarray(rec[key], float)
            if g.shape != w.shape:
                fails.append(f"{where} {key}: shape {g.shape}, recorded {w.shape}")
                continue
            if key == "scalars":
                g, w, t = g[2:4], w[2:4], tol * METRES_PER_RAD
            elif key.endswith(DISCRETE) and not key.endswith("path_raw"):
                if not np.array_equal(g, w, equal_nan=True):
                    fails.append(f"{where} {key}: differs from the recording (a discrete outcome)")
                continue
            elif key == "sample_s":
                t = ROUND_OFF
            else:
                t = tol
            if key in ("knee", "ankle"):        # knots: round-off; coefficients: the solver's tolerance
                nk = _recorded_knots(w)
                e = float(np.max(np.abs(g[:nk] - w[:nk]), initial=0.0))
                if not e <= ROUND_OFF:
                    fails.append(f"{where} {key} knots: differ from the recording by {e:.3g}")
                g, w = g[nk:], w[nk:]
            fin_g, fin_w = np.isfinite(g), np.isfinite(w)
            if not np.array_equal(fin_g, fin_w) or not np.array_equal(g[~fin_w], w[~fin_w], equal_nan=True):
                fails.append(f"{where} {key}: NaN/inf pattern differs from the recording")
                continue
            e = float(np.max(np.abs(g[fin_w] - w[fin_w]), initial=0.0))
            if not e <= t:
                fails.append(f"{where} {key}: differs from the recording by {e:.3g}, beyond the solver's "
                             f"guarantee {t:.3g}")
    end = {"qp_failures": sp.qp_failures, "soft_count": sp.soft_count, "cycles": sp.cycles}
    want = dict(entry["end"])
    if end["cycles"] != want["cycles"] or abs(end["qp_failures"] - want["qp_failures"]) > ties_here \
            or abs(end["soft_count"] - want["soft_count"]) > ties_here:
        fails.append(f"{name}: counters {end}, recorded {want} ({ties_here} ties decided the other way)")
    return fails
