"""Piecewise quintic joint trajectories in swing time (paper eqs. 30–33).

Each segment i covers [knots[i], knots[i+1]] and is a quintic in the
*normalised* time τ = (t − knots[i]) / ΔT_i ∈ [0, 1].  Normalising per segment
keeps the spline QP well conditioned (NOTES.md, "QP solving notes") and is also
the on-wire form of :class:`schemas.messages.Spline`.

Angles are radians inside this module; :meth:`PiecewiseQuintic.to_msg` and
:meth:`PiecewiseQuintic.from_msg` convert to and from the message's degrees.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from schemas.messages import Spline

# d^k/dτ^k of τ^j is FALL[k, j] τ^(j−k): falling factorials j!/(j−k)!.
FALL = np.array([[math.perm(j, k) if j >= k else 0 for j in range(6)] for k in range(6)], dtype=float)


def basis(tau: np.ndarray | float, deriv: int = 0) -> np.ndarray:
    """Row vectors d^deriv/dτ^deriv [1 τ … τ^5], shape (..., 6)."""
    if not 0 <= deriv <= 5:
        raise ValueError(f"derivative order {deriv} not in 0..5")
    tau = np.asarray(tau, dtype=float)
    out = np.zeros(tau.shape + (6,))
    for j in range(deriv, 6):
        out[..., j] = FALL[deriv, j] * tau ** (j - deriv)
    return out


def quintic_boundary(theta0: float, v0: float, a0: float,
                     thetaF: float, vF: float, aF: float, T: float) -> np.ndarray:
    """Minimum-jerk quintic between two boundary states over a duration T (NOTES.md).

    Returns the 6 coefficients in normalised time τ = t/T (so the result plugs
    straight into a :class:`PiecewiseQuintic` segment).  With h = θF − θ0 the
    physical-time coefficients are a0 = θ0, a1 = v0, a2 = α0/2 and

    a3 = [20h − (8vF + 12v0)T − (3α0 − αF)T²] / (2T³)
    a4 = [−30h + (14vF + 16v0)T + (3α0 − 2αF)T²] / (2T⁴)
    a5 = [12h − 6(vF + v0)T + (αF − α0)T²] / (2T⁵)

    and the τ-coefficients are a_k T^k.
    """
    vals = (theta0, v0, a0, thetaF, vF, aF, T)
    if not all(math.isfinite(float(x)) for x in vals):
        raise ValueError(f"quintic_boundary: non-finite boundary state {vals}")
    if T <= 0:
        raise ValueError(f"quintic_boundary: duration must be positive, got {T}")
    h = thetaF - theta0
    c = np.empty(6)
    c[0] = theta0
    c[1] = v0 * T
    c[2] = a0 * T * T / 2.0
    c[3] = (20 * h - (8 * vF + 12 * v0) * T - (3 * a0 - aF) * T * T) / 2.0
    c[4] = (-30 * h + (14 * vF + 16 * v0) * T + (3 * a0 - 2 * aF) * T * T) / 2.0
    c[5] = (12 * h - 6 * (vF + v0) * T + (aF - a0) * T * T) / 2.0
    return c


@dataclass
class PiecewiseQuintic:
    """A C⁰–C² piecewise quintic θ(t), radians, knots in swing time (s).

    ``coeffs[i]`` are the τ-coefficients of segment i.  Evaluation clamps t to
    [knots[0], knots[-1]]; past the end the trajectory holds its final angle
    with zero velocity and acceleration (the joint is parked at landing).
    """

    knots: np.ndarray   # (n+1,) strictly increasing, s
    coeffs: np.ndarray  # (n, 6) rad

    def __post_init__(self) -> None:
        self.knots = np.asarray(self.knots, dtype=float).reshape(-1)
        self.coeffs = np.asarray(self.coeffs, dtype=float).reshape(-1, 6)
        if self.knots.size < 2 or self.coeffs.shape[0] != self.knots.size - 1:
            raise ValueError(f"PiecewiseQuintic: {self.knots.size} knots need {self.knots.size - 1} "
                             f"segments, got {self.coeffs.shape[0]}")
        if not (np.isfinite(self.knots).all() and np.isfinite(self.coeffs).all()):
            raise ValueError("PiecewiseQuintic: knots and coefficients must be finite")
        dT = np.diff(self.knots)
        if (dT <= 0).any():
            raise ValueError(f"PiecewiseQuintic: knots must be strictly increasing, got {self.knots.tolist()}")
        self._init_cache(dT)

    def _init_cache(self, dT: np.ndarray) -> None:
        self._dT = dT
        # Derivative coefficients in τ per order, built on first use, with plain-Python copies:
        # evaluation runs thousands of times per swing and numpy's per-call overhead dominates.
        self._dcs: dict[int, np.ndarray] = {}
        self._dcls: dict[int, list] = {}
        self._kl = self.knots.tolist()
        self._dTl = dT.tolist()
        self._inner = self.knots[1:-1]

    @classmethod
    def trusted(cls, knots: np.ndarray, coeffs: np.ndarray, dT: np.ndarray | None = None) -> "PiecewiseQuintic":
        """Wrap arrays already known valid (float64, finite, (n+1,) increasing knots, (n, 6) coefficients,
        ``dT = np.diff(knots)``) without re-checking them: the planner's own QP solutions, whose knots
        :class:`~services.planning.spline_qp.JointVar` checked.  The arrays are kept, not copied."""
        self = cls.__new__(cls)
        self.knots = knots
        self.coeffs = coeffs
        self._init_cache(np.diff(knots) if dT is None else dT)
        return self

    def _dc(self, d: int) -> np.ndarray:
        c = self._dcs.get(d)
        if c is None:
            c = self._dcs[d] = self.coeffs[:, d:] * FALL[d, d:]
        return c

    def _dcl(self, d: int) -> list:
        c = self._dcls.get(d)
        if c is None:
            c = self._dcls[d] = self._dc(d).tolist()
        return c

    # ------------------------------------------------------------ evaluation
    @property
    def t0(self) -> float:
        return float(self.knots[0])

    @property
    def t_end(self) -> float:
        return float(self.knots[-1])

    def _eval_scalar(self, t: float, deriv: int) -> float:
        kl = self._kl
        if t != t:
            raise ValueError("PiecewiseQuintic.eval: t is NaN")
        if t > kl[-1] and deriv > 0:
            return 0.0
        t = min(max(t, kl[0]), kl[-1])
        seg = min(max(bisect_right(kl, t) - 1, 0), len(kl) - 2)
        dT = self._dTl[seg]
        tau = (t - kl[seg]) / dT
        c = self._dcl(deriv)[seg]
        v = 0.0
        for a in reversed(c):
            v = v * tau + a
        return v / dT ** deriv

    def eval(self, t, deriv: int = 0):
        """θ^(deriv)(t) in rad, rad/s, rad/s², …; vectorised over t (scalar in → float out)."""
        if not 0 <= deriv <= 5:
            raise ValueError(f"derivative order {deriv} not in 0..5")
        if np.ndim(t) == 0:
            return self._eval_scalar(float(t), deriv)
        t = np.asarray(t, dtype=float)
        if np.isnan(t).any():
            raise ValueError("PiecewiseQuintic.eval: t is NaN")
        return self.eval_array(t, deriv)

    def eval_array(self, t: np.ndarray, deriv: int = 0) -> np.ndarray:
        """:meth:`eval` for a float64 array ``t`` known free of NaN (the planner's sample times):
        the same arithmetic, without the argument checks."""
        kl = self._kl
        tc = np.minimum(np.maximum(t, kl[0]), kl[-1])
        # the segment: the number of interior knots ≤ t (t is clamped into the knot span)
        seg = np.searchsorted(self._inner, tc, side="right")
        dT = self._dT[seg]
        tau = tc - self.knots[seg]
        tau /= dT
        c = self._dc(deriv)[seg]
        # Horner, in place: the same multiply-then-add sequence as c₅τ + c₄, (…)τ + c₃, …
        m = c.shape[-1]
        if m == 1:
            val = c[..., 0].copy()
        else:
            val = c[..., m - 1] * tau
            for j in range(m - 2, 0, -1):
                val += c[..., j]
                val *= tau
            val += c[..., 0]
        if deriv:
            val /= dT ** deriv
            val[t > kl[-1]] = 0.0
        return val

    @staticmethod
    def eval_pair(a: "PiecewiseQuintic", b: "PiecewiseQuintic", t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``a.eval_array(t), b.eval_array(t)`` (angles); when the two share their knots (the knee and
        ankle of one plan) the segment look-up and τ are computed once and Horner runs on both rows."""
        if a._kl != b._kl:
            return a.eval_array(t), b.eval_array(t)
        kl = a._kl
        tc = np.minimum(np.maximum(t, kl[0]), kl[-1])
        seg = np.searchsorted(a._inner, tc, side="right")
        tau = tc - a.knots[seg]
        tau /= a._dT[seg]
        ab = np.array([a.coeffs, b.coeffs])[:, seg]         # (2, N, 6)
        val = ab[..., 5] * tau
        for j in range(4, 0, -1):
            val += ab[..., j]
            val *= tau
        val += ab[..., 0]
        return val[0], val[1]

    def state(self, t: float) -> tuple[float, float, float]:
        """(θ, θ̇, θ̈) at t: :meth:`eval` for orders 0–2 with one segment look-up."""
        t = float(t)
        if t != t:
            raise ValueError("PiecewiseQuintic.eval: t is NaN")
        kl = self._kl
        past = t > kl[-1]
        tt = min(max(t, kl[0]), kl[-1])
        seg = min(max(bisect_right(kl, tt) - 1, 0), len(kl) - 2)
        dT = self._dTl[seg]
        tau = (tt - kl[seg]) / dT
        out = []
        for d in (0, 1, 2):
            if d and past:
                out.append(0.0)
                continue
            v = 0.0
            for a in reversed(self._dcl(d)[seg]):
                v = v * tau + a
            out.append(v / dT ** d)
        return out[0], out[1], out[2]

    # ------------------------------------------------------------ conversion
    def to_msg(self) -> Spline:
        """The message form: knots in s, coefficients in degrees (τ-normalised)."""
        return Spline(knots_s=self.knots.tolist(), coeffs=np.degrees(self.coeffs).tolist())

    @classmethod
    def from_msg(cls, msg: Spline) -> "PiecewiseQuintic":
        """From a :class:`schemas.messages.Spline`; raises ValueError on a malformed message."""
        try:
            coeffs = np.radians(np.asarray(msg.coeffs, dtype=float))
        except (TypeError, ValueError) as e:
            raise ValueError(f"Spline: coefficients are not a numeric (n, 6) array: {e}") from None
        if coeffs.ndim != 2 or coeffs.shape[1] != 6:
            raise ValueError(f"Spline: coefficients must be (n, 6), got shape {coeffs.shape}")
        return cls(np.asarray(msg.knots_s, dtype=float), coeffs)

    @classmethod
    def constant(cls, theta: float, t0: float, t1: float) -> "PiecewiseQuintic":
        """Hold θ on [t0, t1]."""
        c = np.zeros((1, 6))
        c[0, 0] = theta
        return cls(np.array([t0, max(t1, t0 + 1e-3)]), c)

    @classmethod
    def through_states(cls, knots, states) -> "PiecewiseQuintic":
        """Minimum-jerk quintics through (θ, θ̇, θ̈) at each knot (one state per knot)."""
        knots = np.asarray(knots, dtype=float)
        if len(states) != len(knots):
            raise ValueError("through_states: one (θ, θ̇, θ̈) per knot")
        co = [quintic_boundary(*states[i], *states[i + 1], knots[i + 1] - knots[i])
              for i in range(len(knots) - 1)]
        return cls(knots, np.array(co))
