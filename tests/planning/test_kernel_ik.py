"""The compiled IK bounds (services/planning/kernel_ik.py) against the numpy reference ik_bounds.joint_bounds
(eqs. 27–29): the same roots, the same lower/upper decisions, the same valid intervals."""
import numpy as np
import pytest

from services.common.leg_model import LegParams
from services.planning.ik_bounds import joint_bounds, joint_bounds_compiled


def _cases(rng, n=400):
    p = LegParams()
    for _ in range(n):
        m = int(rng.integers(1, 40))
        thigh = rng.uniform(-0.6, 0.9, m)
        hip = rng.uniform(0.75, 1.0, m)
        joint = "knee" if rng.random() < 0.5 else "ankle"
        other = rng.uniform(-0.5, 0.4, m) if joint == "knee" else rng.uniform(0.0, 1.6, m)
        lo, hi = (0.0, 1.75) if joint == "knee" else (-0.5, 0.35)
        ground = rng.random(m) < 0.7
        margin = rng.choice([0.0, 0.01, 0.03])
        yield p, joint, thigh, hip, other, lo, hi, ground, margin


def test_compiled_bounds_equal_the_reference():
    rng = np.random.default_rng(23)
    multi = 0
    for case in _cases(rng):
        ref = joint_bounds(*case)
        got = joint_bounds_compiled(*case)
        for a, b, what in ((got.toe.lower, ref.toe.lower, "toe lower"), (got.toe.upper, ref.toe.upper, "toe upper"),
                           (got.heel.lower, ref.heel.lower, "heel lower"), (got.heel.upper, ref.heel.upper, "heel upper"),
                           (got.intervals_lo, ref.intervals_lo, "intervals lo"),
                           (got.intervals_hi, ref.intervals_hi, "intervals hi")):
            assert a.shape == b.shape, what
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=what)   # (libm's trig: to rounding)
        assert np.array_equal(got.count(), ref.count())
        multi += int(ref.intervals_lo.shape[1] > 1)
    assert multi > 0            # cases with more than one valid interval per sample were compared too


def test_compiled_bounds_refuse_an_unknown_joint():
    with pytest.raises(ValueError, match="joint must be"):
        joint_bounds_compiled(LegParams(), "hip", [0.1], [0.9], [0.0], 0.0, 1.0, [True])
