"""The compiled EKF as an object: :class:`CompiledLegEKF`, the drop-in twin of :class:`~services.estimation.ekf.LegEKF`.

Its state lives in the fixed-size arrays of :mod:`~services.estimation.kernel_layout`; :meth:`step` takes one
sample, :meth:`step_frames` a whole batch (one kernel call for the 10 frames of a ``sensors/batch``).  The
plain numpy :class:`LegEKF` stays the reference: the rare step whose projection needs piqp (no closed-form
active set fits) is stepped by a reference filter loaded with the same state, and ``ekf.projection_solver =
"piqp"`` runs the reference throughout.  ``tests/estimation/test_compiled_ekf.py`` checks that the two agree.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.leg_model import LegModel
from services.estimation import kernel_layout as K
from services.estimation.ekf import COUNTERS, EKFParams, Estimate, LegEKF

_WHY_REF = 99           # the reason is the reference's own text (a step it took)


def param_array(p: EKFParams, tol: float = 5e-10, max_iter: int = 8, tau_s: float = 1.0) -> np.ndarray:
    """EKFParams (plus the projector's ``tol``/``max_iter`` and the gravity tracker's τ) as the kernel's ``pa``."""
    a = np.zeros(K.NP)
    vals = {K.P_SG: p.sigma_gyro, K.P_SA: p.sigma_accel, K.P_SL: p.sigma_lidar, K.P_SF: p.sigma_foot,
            K.P_DYN: p.accel_dyn_gain, K.P_GYRO_GAIN: p.accel_gyro_gain,
            K.P_CORR: math.sqrt(max(p.accel_corr_time_s, p.dt) / p.dt), K.P_USE_LIDAR: float(bool(p.use_lidar)),
            K.P_LMIN: p.lidar_min_m, K.P_LMAX: p.lidar_max_m, K.P_GRANGE: p.gyro_range, K.P_ARANGE: p.accel_range,
            K.P_TOE_DELAY: p.toe_delay_s, K.P_MIN_SWING: p.min_swing_s, K.P_IMPACT: p.impact_sigma_v,
            K.P_GATE_A: p.gate_accel, K.P_GATE_L: p.gate_lidar, K.P_GATE_T: p.gate_toe, K.P_MAX_POS: p.max_pos_std_m,
            K.P_MAX_CONSEC: p.max_consecutive_rejections, K.P_INIT_TILT: p.init_sigma_tilt,
            K.P_INIT_POS: p.init_sigma_pos, K.P_INIT_VEL: p.init_sigma_vel, K.P_DT: p.dt, K.P_G: p.gravity,
            K.P_TOL: tol, K.P_MAX_ITER: max_iter, K.P_TAU: tau_s}
    for i, v in vals.items():
        a[i] = float(v)
    return a


def model_array(m: LegModel) -> np.ndarray:
    """The leg model's scalar fast-path constants as the kernel's ``md``."""
    a = np.zeros(K.NM)
    a[K.M_RTI:K.M_RTI + 9] = m.R_TI9
    a[K.M_RTIT:K.M_RTIT + 9] = m.R_TI9_T
    a[K.M_RI:K.M_RI + 3] = m.r_I3
    a[K.M_HIP:K.M_HIP + 3] = m.hip_in_imu3
    a[K.M_LID:K.M_LID + 3] = m.lidar_in_imu3
    a[K.M_BEAM:K.M_BEAM + 3] = m.beam_in_imu3
    a[K.M_TX:K.M_TX + 3] = m.thigh_x_in_imu3
    a[K.M_FEMUR:K.M_FEMUR + 3] = m.femur_in_imu3
    p = m.params
    a[K.M_LT], a[K.M_LS], a[K.M_AH] = p.thigh_length_m, p.shank_length_m, p.ankle_height_m
    a[K.M_TOE], a[K.M_HEEL] = p.toe_forward_m, p.heel_back_m
    a[K.M_RTI_IDENTITY] = float(np.array_equal(m.R_TI, np.eye(3)))
    return a


def _f(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def frame_row(row: np.ndarray, t, gyro, accel, knee, ankle, lidar_range, lidar_valid, stance, saturated) -> None:
    """One sample's inputs into a row of the kernel's ``inp`` (a value that is not a number becomes NaN, which
    the kernel rejects exactly where the reference's conversion fails)."""
    row[K.I_T] = float(t)
    try:
        g = [float(v) for v in gyro]
        a = [float(v) for v in accel]
        if len(g) != 3 or len(a) != 3:
            raise ValueError
    except (TypeError, ValueError):
        g = a = [math.nan] * 3
    row[K.I_G0:K.I_G0 + 3] = g
    row[K.I_A0:K.I_A0 + 3] = a
    row[K.I_KNEE] = _f(knee)
    row[K.I_ANKLE] = _f(ankle)
    row[K.I_HAS_LIDAR] = 0.0 if lidar_range is None else 1.0
    row[K.I_LIDAR] = math.nan if lidar_range is None else _f(lidar_range)
    row[K.I_LIDAR_VALID] = float(bool(lidar_valid))
    row[K.I_STANCE] = float(bool(stance))
    row[K.I_SAT] = float(bool(saturated))


def estimate_from_row(o: np.ndarray) -> Estimate:
    """The :class:`Estimate` of one row of the kernel's ``out``."""
    ol = o.tolist()
    pts = {name: tuple(ol[K.O_PTS + 3 * k:K.O_PTS + 3 * k + 3]) for k, name in enumerate(K.POINTS)}
    x = o[K.O_X:K.O_X + K.N].copy()
    return Estimate(t=math.nan, q=x[0:4], p=x[4:7], v=x[7:10], points=pts, thigh_angle=ol[K.O_THIGH],
                    hip_height=ol[K.O_HIP_H], cov_diag=o[K.O_COV:K.O_COV + K.N].copy(),
                    stance=bool(ol[K.O_STANCE]), toe_active=bool(ol[K.O_TOE_ACTIVE]),
                    lidar_used=bool(ol[K.O_LIDAR_USED]), knee=ol[K.O_KNEE], ankle=ol[K.O_ANKLE])


class CompiledLegEKF:
    """:class:`LegEKF` (paper section II-A) on the compiled kernel: same inputs, state, counters and estimates."""

    compiled = True

    def __init__(self, model: LegModel | None = None, params: EKFParams | None = None):
        from services.common.jit import warm

        warm()                                   # compiled at install; loaded (or, first, compiled) here
        from services.estimation.kernel_step import ekf_batch

        self._batch = ekf_batch
        self.model = model or LegModel()
        self.params = params or EKFParams()
        self.md = model_array(self.model)
        self.pa = param_array(self.params)
        self.sf = np.zeros(K.SF)
        self.sf[K.SIG0:K.SIG0 + K.N * K.N] = np.eye(K.N).ravel()
        self.sf[[K.T_LAST, K.ONSET_T, K.END_T]] = -math.inf
        self.si = np.zeros(K.SI, np.int64)
        self.cnt = np.zeros(K.NC, np.int64)
        self._ref: LegEKF | None = None
        self._why_ref = ""
        self.reference_steps = 0                 # steps taken by the reference (projection needed piqp)
        self.last: Estimate | None = None
        self._inp1 = np.zeros((1, K.NI))
        self._out1 = np.zeros((1, K.NO))

    # -- the reference's attributes
    @property
    def x(self) -> np.ndarray:
        return self.sf[K.X0:K.X0 + K.N].copy()

    @property
    def Sigma(self) -> np.ndarray:
        return self.sf[K.SIG0:K.SIG0 + K.N * K.N].reshape(K.N, K.N).copy()

    @property
    def counters(self) -> dict[str, int]:
        return dict(zip(COUNTERS, self.cnt.tolist()))

    @property
    def diverged(self) -> bool:
        return bool(self.si[K.DIVERGED])

    @property
    def initialized(self) -> bool:
        return bool(self.si[K.INIT])

    @property
    def stance(self) -> bool:
        return bool(self.si[K.STANCE])

    @property
    def t(self) -> float:
        return float(self.sf[K.T_LAST])

    @property
    def why_diverged(self) -> str:
        w = int(self.si[K.WHY])
        if w == _WHY_REF:
            return self._why_ref
        v = float(self.sf[K.WHY_VAL])
        return {K.WHY_NONE: "", K.WHY_S_NOT_PD: "innovation covariance not positive definite",
                K.WHY_PROJ_SINGULAR: "singular covariance in the projection", K.WHY_NONFINITE: "non-finite state",
                K.WHY_POS_STD: f"position std {v:.2f} m",
                K.WHY_GATED: f"{K.CONSEC_NAMES[int(self.si[K.WHY_K])]} innovations gated {int(v)} times in a row",
                }.get(w, "")

    def _diverge(self, why: str) -> None:
        """:meth:`LegEKF._diverge` (declared from outside the kernel)."""
        if not self.si[K.DIVERGED]:
            self.cnt[K.C_DIVERGENCES] += 1
        self.si[K.DIVERGED] = 1
        self.si[K.WHY] = _WHY_REF
        self._why_ref = why

    def set_params(self, params: EKFParams) -> None:
        """Live tuning: takes effect at the next step."""
        self.params = params
        self.pa = param_array(params)
        if self._ref is not None:
            self._ref.set_params(params)

    # -- stepping
    def step(self, t: float, gyro, accel, knee: float, ankle: float, lidar_range: float | None,
             lidar_valid: bool, stance: bool, imu_saturated: bool = False) -> Estimate:
        """:meth:`LegEKF.step`: one sample."""
        frame_row(self._inp1[0], t, gyro, accel, knee, ankle, lidar_range, lidar_valid, stance, imu_saturated)
        self.step_frames(self._inp1, self._out1)
        e = estimate_from_row(self._out1[0])
        e.t = float(t)
        self.last = e
        return e

    def step_frames(self, inp: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Steps every row of ``inp`` (n, NI) in turn, estimates into ``out`` (n, NO): one kernel call unless a
        step needs the reference (piqp in the projection, or ``ekf.projection_solver = "piqp"``)."""
        n = inp.shape[0]
        i = 0
        while i < n:
            if self.params.projection_solver == "piqp":
                j = i
            else:
                j = self._batch(self.sf, self.si, self.cnt, self.pa, self.md, inp, out, i)
            if j >= n:
                break
            self._reference_step(inp[j], out[j])
            i = j + 1
        return out

    # -- the reference, for the steps the kernel hands over
    def _reference(self) -> LegEKF:
        if self._ref is None:
            self._ref = LegEKF(self.model, self.params)
        return self._ref

    def _reference_step(self, row: np.ndarray, o: np.ndarray) -> None:
        r = self.to_reference()
        lid = row[K.I_LIDAR] if row[K.I_HAS_LIDAR] else None
        e = r.step(float(row[K.I_T]), row[K.I_G0:K.I_G0 + 3].tolist(), row[K.I_A0:K.I_A0 + 3].tolist(),
                   float(row[K.I_KNEE]), float(row[K.I_ANKLE]), lid, bool(row[K.I_LIDAR_VALID]),
                   bool(row[K.I_STANCE]), bool(row[K.I_SAT]))
        self.from_reference(r)
        self.reference_steps += 1
        o[K.O_X:K.O_X + K.N] = e.q.tolist() + e.p.tolist() + e.v.tolist()
        o[K.O_COV:K.O_COV + K.N] = e.cov_diag
        for k, name in enumerate(K.POINTS):
            o[K.O_PTS + 3 * k:K.O_PTS + 3 * k + 3] = e.points[name]
        o[K.O_THIGH], o[K.O_HIP_H] = e.thigh_angle, e.hip_height
        o[K.O_STANCE], o[K.O_TOE_ACTIVE], o[K.O_LIDAR_USED] = e.stance, e.toe_active, e.lidar_used
        o[K.O_KNEE], o[K.O_ANKLE], o[K.O_DIVERGED] = e.knee, e.ankle, r.diverged

    def to_reference(self, r: LegEKF | None = None) -> LegEKF:
        """A reference :class:`LegEKF` holding this filter's exact state (a new one, or ``r``)."""
        r = r or self._reference()
        sf, si = self.sf, self.si
        r.x = sf[K.X0:K.X0 + K.N].copy()
        r.Sigma = sf[K.SIG0:K.SIG0 + K.N * K.N].reshape(K.N, K.N).copy()
        r.initialized, r.diverged = bool(si[K.INIT]), bool(si[K.DIVERGED])
        r.why_diverged = self.why_diverged
        r.stance, r.anchored_this_stance = bool(si[K.STANCE]), bool(si[K.ANCHORED])
        r.t, r.stance_onset_t, r.stance_end_t = float(sf[K.T_LAST]), float(sf[K.ONSET_T]), float(sf[K.END_T])
        r.knee, r.ankle = float(sf[K.KNEE]), float(sf[K.ANKLE])
        r._consec = {k: int(si[K.CONSEC0 + i]) for i, k in enumerate(K.CONSEC_NAMES)}
        r.tilt.g = sf[K.TILT_G:K.TILT_G + 3].tolist() if si[K.TILT_HAS_G] else None
        r.tilt.age = float(sf[K.TILT_AGE])
        r.tilt.started = bool(si[K.TILT_STARTED])
        r.counters = self.counters
        ps = r.projector.stats
        for i, name in enumerate(K.PS_FIELDS):
            setattr(ps, name, int(si[K.PS0 + i]))
        ps.max_violation = float(sf[K.MAX_VIOL])
        return r

    def from_reference(self, r: LegEKF) -> None:
        """Take the state of a reference :class:`LegEKF` (after a step it took)."""
        sf, si = self.sf, self.si
        sf[K.X0:K.X0 + K.N] = r.x
        sf[K.SIG0:K.SIG0 + K.N * K.N] = np.asarray(r.Sigma).ravel()
        si[K.INIT], si[K.DIVERGED] = int(r.initialized), int(r.diverged)
        self._why_ref = r.why_diverged
        si[K.WHY] = _WHY_REF if r.why_diverged else K.WHY_NONE
        si[K.STANCE], si[K.ANCHORED] = int(r.stance), int(r.anchored_this_stance)
        sf[K.T_LAST], sf[K.ONSET_T], sf[K.END_T] = r.t, r.stance_onset_t, r.stance_end_t
        sf[K.KNEE], sf[K.ANKLE] = r.knee, r.ankle
        for i, k in enumerate(K.CONSEC_NAMES):
            si[K.CONSEC0 + i] = r._consec[k]
        si[K.TILT_HAS_G] = int(r.tilt.g is not None)
        if r.tilt.g is not None:
            sf[K.TILT_G:K.TILT_G + 3] = r.tilt.g
        sf[K.TILT_AGE] = r.tilt.age
        si[K.TILT_STARTED] = int(r.tilt.started)
        self.cnt[:] = [r.counters[k] for k in COUNTERS]
        ps = r.projector.stats
        for i, name in enumerate(K.PS_FIELDS):
            si[K.PS0 + i] = getattr(ps, name)
        sf[K.MAX_VIOL] = ps.max_violation


def make_ekf(model: LegModel, params: EKFParams, kernel: str = "compiled"):
    """The EKF of ``ekf.kernel``: the compiled kernel, or the plain numpy reference."""
    if kernel == "reference":
        return LegEKF(model, params)
    if kernel != "compiled":
        raise ValueError(f"ekf.kernel {kernel!r}: expected 'compiled' or 'reference'")
    try:
        return CompiledLegEKF(model, params)
    except ImportError as e:           # an environment without numba (e.g. the leg's .venv-osl): say so, go on
        import logging

        logging.getLogger("swingsafe.estimation").warning("compiled EKF unavailable (%s): using the reference", e)
        return LegEKF(model, params)
