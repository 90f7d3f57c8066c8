"""Constraint projection (eqs. 16–23): feasible to 1e-9, and the Σ⁻¹-nearest such point."""
import numpy as np
import pytest

from services.common.leg_model import rot_to_quat, rpy_matrix
from services.estimation.ekf import LegEKF
from services.estimation.projection import Projector


def _sigma(rng, q, scale=1e-4):
    A = rng.normal(size=(10, 10))
    S = A @ A.T * scale + np.eye(10) * scale * 0.01
    P = np.eye(10)
    P[:4, :4] -= np.outer(q, q)
    return P @ S @ P + 1e-12 * np.pad(np.outer(q, q), (0, 6))


def _state(ekf, rng, pitch_deg, knee, ankle, toe_z=0.0, toe_x=0.0):
    """A unit-q state whose toe is at (toe_x, 0, toe_z)."""
    q = rot_to_quat(rpy_matrix((0.0, pitch_deg, 0.0)) @ ekf.model.R_TI)
    c = np.array(ekf.model.imu_frame_points_fast(knee, ankle)["toe"])
    from services.common.leg_model import quat_to_rot
    p = np.array([toe_x, 0.0, toe_z]) - quat_to_rot(q) @ c
    return np.concatenate((q, p, rng.normal(size=3) * 0.1))


def _max_violation(cons, x):
    g, _, n_eq = cons(x)
    return max(max(abs(v) for v in g[:n_eq]), max(0.0, -min(g[n_eq:])))


@pytest.mark.parametrize("stance", [False, True])
def test_projection_satisfies_every_constraint_to_1e9(stance):
    rng = np.random.default_rng(10)
    ekf = LegEKF()
    for k in range(40):
        knee, ankle = rng.uniform(0, 1.0), rng.uniform(-0.3, 0.3)
        x = _state(ekf, rng, rng.uniform(-30, 30), knee, ankle, toe_z=rng.uniform(-0.01, 0.05) if not stance else 0.0)
        Sigma = _sigma(rng, x[:4])
        # a perturbation like an update step: off the sphere, some yaw, toe off the origin, toe/heel below ground
        x_hat = x + np.concatenate((rng.normal(size=4) * 3e-3, rng.normal(size=3) * 5e-3, rng.normal(size=3) * 1e-2))
        c = ekf.model.imu_frame_points_fast(knee, ankle)
        cons = ekf.constraints(c["toe"], c["heel"], stance)
        xp = ekf.project(x_hat, Sigma, c["toe"], c["heel"], stance)
        assert _max_violation(cons, xp) <= 1e-9, k
        assert abs(np.linalg.norm(xp[:4]) - 1.0) <= 1e-9
    assert ekf.projector.stats.unconverged == 0


def test_inequality_case_solves_the_linearised_qp_of_eqs_21_23():
    """Toe below the ground: piqp's phase-1 point satisfies the KKT conditions of the linearised QP
    (stationarity in the Σ⁻¹ metric, multiplier signs of eq. 23), and phase 2 only polishes it."""
    rng = np.random.default_rng(11)
    ekf = LegEKF()
    for k in range(10):
        knee, ankle = rng.uniform(0.2, 1.0), rng.uniform(-0.2, 0.2)
        x = _state(ekf, rng, rng.uniform(-20, 20), knee, ankle, toe_z=-0.004)      # toe 4 mm below ground
        x[:4] += np.array([0.0, 1.0, 0.0, 1.0]) * 2e-3 * rng.normal()             # and some yaw
        x[:4] /= np.linalg.norm(x[:4])
        Sigma = _sigma(rng, x[:4], 1e-5)
        c = ekf.model.imu_frame_points_fast(knee, ankle)
        cons = ekf.constraints(c["toe"], c["heel"], False)
        g, J, n_eq = cons(x)
        p1 = Projector(max_iter=0, solver="piqp")
        x1 = p1.project(x, Sigma, cons)
        assert p1.stats.qp_calls == 1 and p1.stats.qp_failures == 0
        # the closed-form active-set enumeration (the default) finds the same point
        pk = Projector(max_iter=0, solver="kkt")
        xk = pk.project(x, Sigma, cons)
        assert pk.stats.active_set_solves == 1 and pk.stats.qp_calls == 0
        np.testing.assert_allclose(xk, x1, atol=1e-8)
        lin = np.array(g) + J @ (x1 - x)
        np.testing.assert_allclose(lin[:n_eq], 0.0, atol=1e-9)          # eq. 22, linearised
        assert lin[n_eq:].min() >= -1e-9                                  # eq. 23 (erratum: ≤), linearised
        act = [n_eq + i for i in range(2) if lin[n_eq + i] < 1e-7]
        assert n_eq in act                                                # the toe constraint binds
        # stationarity: Σ⁻¹ (x1 − x̂) = −A_eqᵀ λ + G_actᵀ μ  (G = ∂g_in/∂x for g_in ≥ 0), μ ≥ 0
        M = Sigma @ J[list(range(n_eq)) + act].T
        coef, *_ = np.linalg.lstsq(M, x1 - x, rcond=None)
        np.testing.assert_allclose(M @ coef, x1 - x, atol=1e-9)
        assert np.all(coef[n_eq:] >= -1e-9)
        # the nonlinear polish stays next to it and is feasible
        xp = ekf.project(x, Sigma, c["toe"], c["heel"], False)
        assert _max_violation(cons, xp) <= 1e-9
        assert np.max(np.abs(xp - x1)) < 1e-4


def test_projection_of_a_feasible_point_is_the_identity():
    rng = np.random.default_rng(12)
    ekf = LegEKF()
    x = _state(ekf, rng, 10.0, 0.5, 0.0, toe_z=0.03)
    c = ekf.model.imu_frame_points_fast(0.5, 0.0)
    xp = Projector().project(x, _sigma(rng, x[:4]), ekf.constraints(c["toe"], c["heel"], False))
    np.testing.assert_array_equal(xp, x)


def test_unit_norm_only_is_a_radial_normalisation_with_a_tangent_covariance():
    """With Σ q = ε q (what the EKF keeps), fixing |q| must not move position, velocity or tilt."""
    rng = np.random.default_rng(13)
    ekf = LegEKF()
    x = _state(ekf, rng, 5.0, 0.3, 0.0, toe_z=0.05)
    x_hat = x.copy()
    x_hat[:4] *= 1.001
    c = ekf.model.imu_frame_points_fast(0.3, 0.0)
    xp = Projector().project(x_hat, _sigma(rng, x[:4]), ekf.constraints(c["toe"], c["heel"], False))
    np.testing.assert_allclose(xp, x, atol=1e-8)


def test_flat_foot_below_ground_both_inequalities_kkt_equals_piqp():
    rng = np.random.default_rng(14)
    ekf = LegEKF()
    for k in range(6):
        th, knee = np.radians(rng.uniform(-10, 10)), rng.uniform(0.1, 0.5)
        ankle = knee - th                                      # foot pitch θh − θk + θa = 0: flat
        x = _state(ekf, rng, np.degrees(th), knee, ankle, toe_z=0.0)
        x[6] -= 0.004                                          # the whole foot 4 mm into the ground
        Sigma = _sigma(rng, x[:4], 1e-5)
        c = ekf.model.imu_frame_points_fast(knee, ankle)
        cons = ekf.constraints(c["toe"], c["heel"], False)
        assert min(cons(x)[0][2:]) < -0.003
        pk, pq = Projector(solver="kkt", unit_block=slice(0, 4)), Projector(solver="piqp", unit_block=slice(0, 4))
        xk, xq = pk.project(x, Sigma, cons), pq.project(x, Sigma, cons)
        assert pq.stats.qp_calls == 1 and pq.stats.qp_failures == 0
        assert _max_violation(cons, xk) <= 1e-9 and _max_violation(cons, xq) <= 1e-9
        np.testing.assert_allclose(xk, xq, atol=1e-7)


def test_ekf_with_either_solver_gives_the_same_estimates():
    from services.estimation.ekf import EKFParams
    from services.estimation.synthetic import make_walk, run_ekf

    w = make_walk(1, seed=15)
    a = LegEKF(params=EKFParams(projection_solver="kkt"))
    b = LegEKF(params=EKFParams(projection_solver="piqp"))
    ea, eb = run_ekf(a, w, stop=1100), run_ekf(b, w, stop=1100)
    assert b.counters["projection_qp_calls"] > 20 and a.counters["projection_active_set"] > 20
    assert a.counters["projection_qp_calls"] <= 2
    np.testing.assert_allclose(ea["toe"], eb["toe"], atol=1e-6)
    np.testing.assert_allclose(ea["heel"], eb["heel"], atol=1e-6)


def test_closed_form_small_spd_solve_equals_lapack():
    from services.estimation.projection import chol_solve

    rng = np.random.default_rng(16)
    for n in range(1, 7):
        for _ in range(20):
            A = rng.normal(size=(n, n))
            M = A @ A.T + 1e-3 * np.eye(n)
            b = rng.normal(size=n)
            ref = np.linalg.solve(M, b)
            np.testing.assert_allclose(chol_solve(M.tolist(), b.tolist()), ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
        with pytest.raises(np.linalg.LinAlgError):                 # not positive definite, as dposv says
            chol_solve((-np.eye(n)).tolist(), [1.0] * n)
    with pytest.raises(np.linalg.LinAlgError):
        chol_solve([[1.0, 2.0], [2.0, 1.0]], [1.0, 1.0])            # indefinite 2×2
    with pytest.raises(np.linalg.LinAlgError):
        chol_solve([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [1.0, 1.0, 1.0])   # singular (dependent rows)


def test_feasible_state_skips_the_qp_and_lazy_jacobians_are_not_evaluated():
    """An already-feasible state costs one evaluation of g: no QP, no Jacobian (cons returns it lazily)."""
    rng = np.random.default_rng(17)
    ekf = LegEKF()
    x = _state(ekf, rng, 10.0, 0.5, 0.0, toe_z=0.03)
    c = ekf.model.imu_frame_points_fast(0.5, 0.0)
    calls = {"g": 0, "J": 0}
    full = ekf.constraints(c["toe"], c["heel"], False)

    def cons(xx):
        calls["g"] += 1
        g, J, n_eq = full(xx)

        def jac():
            calls["J"] += 1
            return J
        return g, jac, n_eq

    p = Projector()
    assert p.project(x, _sigma(rng, x[:4]), cons) is x
    assert calls == {"g": 1, "J": 0} and p.stats.skipped == 1
    # one with a yaw: the QP runs, the Jacobian is evaluated at x̂ (phase 1) and the Newton check needs g only
    x2 = x.copy()
    x2[:4] += np.array([0.0, 0.0, 0.0, 1.0]) * 1e-4
    x2[:4] /= np.linalg.norm(x2[:4])
    xp = p.project(x2, _sigma(rng, x2[:4]), cons)
    assert p.stats.skipped == 1 and calls["J"] >= 1 and calls["g"] - 1 >= calls["J"] + 1
    assert _max_violation(full, xp) <= 1e-9
