"""The heel-strike impact: the hip keeps its swing velocity through the landing (rig.impact_s)."""
import numpy as np

from services.acquisition.node import AcquisitionNode
from services.common.config import Config
from services.common.lockstep import run_batch
from services.planning.node import PlanningNode


def _landing_jumps(impact_s: float) -> np.ndarray:
    cfg = Config.load(sets=["rig.controller=minjerk", "rig.seed=3", f"rig.impact_s={impact_s}"])
    rows = []

    def on_step(nodes):
        s = nodes[0].sim
        rows.append((0 if s.phase == "stance" else 1, *s.hip_vel))

    run_batch([AcquisitionNode, PlanningNode], cfg, until=lambda n: n[0].sim.t >= 5.0, on_step=on_step)
    a = np.array(rows)
    land = np.where((a[:-1, 0] == 1) & (a[1:, 0] == 0))[0]
    assert land.size >= 3
    return np.abs(a[land + 1, 1:] - a[land, 1:]).max(axis=1)


def test_hip_velocity_is_continuous_through_landing_and_jumps_without_the_impact():
    assert _landing_jumps(0.06).max() < 0.05          # m/s: C¹ through heel strike
    assert np.median(_landing_jumps(0.0)) > 0.3       # the old instantaneous landing (≈ 0.7 m/s)
