"""The one leg model of SwingSafe (paper Fig. 1).

Every consumer — the pybullet rig (through :mod:`services.common.urdf`), the EKF,
the IK bounds and the dashboard — computes the hip H, knee K, ankle A, heel L,
toe T, IMU point I and LIDAR origin Lid0 / beam direction from one
:class:`LegParams`.

Conventions (ARCHITECTURE.md): world x forward, y left, z up, ground at z = 0.
Inside the algorithms angles are radians.  In the sagittal plane an angle that
is "positive in flexion" for a segment is a rotation ``R_y(-angle)``:

* thigh angle θh > 0: the knee is ahead of the hip;
* knee flexion θk > 0: the shank rotates backwards from the thigh, ``R_y(+θk)``;
* ankle dorsiflexion θa > 0: the toe rotates up, ``R_y(-θa)``.

So the shank's global angle is θs = θh − θk and the foot's global pitch is
φ = θh − θk + θa (0 = foot flat when the shank is vertical).

Frames.  The *thigh frame* has its origin at the hip joint; at θh = 0 its axes
are the world's, with the femur along −z.  The *IMU frame* I is fixed to the
thigh at ``imu_offset_m`` with mounting rotation ``imu_rpy_deg``; the EKF state
(q, p) is that frame's orientation R_OI (IMU → world) and origin.  Every point
of the leg is then ``p + R_OI(q) c(θk, θa)`` with ``c`` in IMU coordinates,
which makes the Jacobians the EKF needs (eqs. 8, 10, 12, 18–20) simple.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from services.common.knobs import Configurable, knob

POINTS = ("hip", "knee", "ankle", "heel", "toe", "imu", "lidar")


@dataclass(frozen=True)
class LegParams(Configurable):
    """Segment lengths and sensor mountings, SI units (metres, degrees for mountings); keys ``leg.<field>``
    (``services/common/params.py``)."""

    thigh_length_m: float = knob("leg.thigh_length_m")
    shank_length_m: float = knob("leg.shank_length_m")
    ankle_height_m: float = knob("leg.ankle_height_m")
    heel_back_m: float = knob("leg.heel_back_m")
    toe_forward_m: float = knob("leg.toe_forward_m")
    # IMU on the front of the prosthesis' thigh socket, in the thigh frame.
    imu_offset_m: tuple[float, float, float] = knob("leg.imu_offset_m")
    imu_rpy_deg: tuple[float, float, float] = knob("leg.imu_rpy_deg")
    # LIDAR origin Lid0 on the thigh, and its mounting rotation; its beam is the
    # LIDAR frame's −z axis (a positive pitch here tilts the beam forward).
    lidar_offset_m: tuple[float, float, float] = knob("leg.lidar_offset_m")
    lidar_rpy_deg: tuple[float, float, float] = knob("leg.lidar_rpy_deg")

    def replace(self, **kw) -> "LegParams":
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d.update(kw)
        return LegParams(**d)


# ---------------------------------------------------------------- rotations

def rot_y(angle: np.ndarray | float) -> np.ndarray:
    """R_y(angle), vectorised: shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 2] = s
    out[..., 1, 1] = 1.0
    out[..., 2, 0] = -s
    out[..., 2, 2] = c
    return out


def rpy_matrix(rpy_deg) -> np.ndarray:
    """Rotation from roll-pitch-yaw (degrees, applied x then y then z): Rz Ry Rx."""
    r, p, y = np.radians(np.asarray(rpy_deg, dtype=float))
    cx, sx, cy, sy, cz, sz = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """R(q) for q = (w, x, y, z), homogeneous quadratic form, vectorised (..., 4) → (..., 3, 3).

    The homogeneous form ``(w² − u·u) I + 2 u uᵀ + 2 w [u]×`` equals the rotation
    for unit q and has the simple derivative of :func:`drot_vec_dq`.
    """
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    out[..., 0, 0] = ww + xx - yy - zz
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = ww - xx + yy - zz
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = ww - xx - yy + zz
    return out


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w ≥ 0 from a rotation matrix (3, 3)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def drot_vec_dq(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """∂(R(q) v)/∂q, shape (3, 4), for the homogeneous R of :func:`quat_to_rot`."""
    w, u = q[0], q[1:]
    J = np.empty((3, 4))
    J[:, 0] = 2 * (w * v + np.cross(u, v))
    uv = u @ v
    # ∂/∂u of [(w² − u·u) v + 2 u (u·v) + 2 w u × v]
    J[:, 1:] = -2 * np.outer(v, u) + 2 * uv * np.eye(3) + 2 * np.outer(u, v) - 2 * w * _skew(v)
    return J


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def thigh_angle_from_rot(R_thigh: np.ndarray) -> np.ndarray:
    """Global (sagittal) thigh angle, rad, positive in flexion, from thigh rotation(s)."""
    axis = -np.asarray(R_thigh)[..., :, 2]  # femur direction, hip → knee
    return np.arctan2(axis[..., 0], -axis[..., 2])


# ---------------------------------------------------------------- scalar fast path (the 1 kHz EKF)
#
# The same formulas as the vectorised functions above, evaluated with Python floats: on 3-vectors a numpy
# call costs about a microsecond, so the EKF's per-sample kinematics (eqs. 8, 10, 12, 17–20) use these.
# Rotations are row-major 9-tuples, Jacobians are rows (lists) over q = (w, x, y, z).
# ``tests/common/test_leg_model.py`` checks every one against its vectorised twin to 1e-12.

def quat_to_rot9(q) -> tuple:
    """:func:`quat_to_rot` (homogeneous form) of one quaternion, as a row-major 9-tuple."""
    w, x, y, z = q
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    return (ww + xx - yy - zz, 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), ww - xx + yy - zz, 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), ww - xx - yy + zz)


def rot9_apply(R, v) -> tuple:
    """R v for a row-major 9-tuple R and a 3-vector v."""
    v0, v1, v2 = v
    return (R[0] * v0 + R[1] * v1 + R[2] * v2,
            R[3] * v0 + R[4] * v1 + R[5] * v2,
            R[6] * v0 + R[7] * v1 + R[8] * v2)


def drot_vec_dq_rows(q, v) -> tuple[list, list, list]:
    """:func:`drot_vec_dq` of one (q, v): ∂(R(q) v)/∂q as three rows (x, y, z) of 4."""
    w, a, b, c = q
    v0, v1, v2 = v
    uv = a * v0 + b * v1 + c * v2
    # column w: 2 (w v + u × v); columns u: −2 v uᵀ + 2 (u·v) I + 2 u vᵀ − 2 w [v]×
    return ([2 * (w * v0 + b * v2 - c * v1), 2 * uv, 2 * (a * v1 - b * v0 + w * v2), 2 * (a * v2 - c * v0 - w * v1)],
            [2 * (w * v1 + c * v0 - a * v2), 2 * (b * v0 - a * v1 - w * v2), 2 * uv, 2 * (b * v2 - c * v1 + w * v0)],
            [2 * (w * v2 + a * v1 - b * v0), 2 * (c * v0 - a * v2 + w * v1), 2 * (c * v1 - b * v2 - w * v0), 2 * uv])


def drot_vec_dq_z(q, v) -> list:
    """The third row of :func:`drot_vec_dq_rows`: ∂(R(q) v)_z/∂q (heights: eqs. 10, 19, 20)."""
    w, a, b, c = q
    v0, v1, v2 = v
    return [2 * (w * v2 + a * v1 - b * v0), 2 * (c * v0 - a * v2 + w * v1), 2 * (c * v1 - b * v2 - w * v0),
            2 * (a * v0 + b * v1 + c * v2)]


def gravity_direction_rows(q) -> tuple[list, list, list]:
    """∂h1/∂q of eq. 8 (:meth:`LegModel.gravity_direction`, columns of q) as three rows of 4."""
    w, x, y, z = q
    return ([-2 * y, 2 * z, -2 * w, 2 * x], [2 * x, 2 * w, 2 * z, 2 * y], [2 * w, -2 * x, -2 * y, 2 * z])


# ---------------------------------------------------------------- the model

@dataclass
class LegModel:
    """Kinematics of Fig. 1 from one :class:`LegParams`."""

    params: LegParams = field(default_factory=LegParams)

    def __post_init__(self) -> None:
        p = self.params
        self.R_TI = rpy_matrix(p.imu_rpy_deg)          # IMU frame → thigh frame
        self.R_TL = rpy_matrix(p.lidar_rpy_deg)        # LIDAR frame → thigh frame
        self.r_I = np.asarray(p.imu_offset_m, float)  # IMU origin in thigh frame
        self.r_L = np.asarray(p.lidar_offset_m, float)
        self.beam_thigh = self.R_TL @ np.array([0.0, 0.0, -1.0])
        # Lid0 and beam in IMU coordinates: constant, so eq. 10 is cheap.
        self.lidar_in_imu = self.R_TI.T @ (self.r_L - self.r_I)
        self.beam_in_imu = self.R_TI.T @ self.beam_thigh
        self.hip_in_imu = self.R_TI.T @ (-self.r_I)
        self._fast_init()

    # -- points below the hip, in the thigh frame, vectorised over knee/ankle
    def thigh_frame_points(self, knee: np.ndarray, ankle: np.ndarray) -> dict[str, np.ndarray]:
        """Knee, ankle, heel and toe in the thigh frame (origin at the hip), (..., 3)."""
        p = self.params
        knee = np.asarray(knee, float)
        ankle = np.asarray(ankle, float)
        shape = np.broadcast(knee, ankle).shape
        Rk = rot_y(np.broadcast_to(knee, shape))                 # shank in thigh
        Rf = Rk @ rot_y(-np.broadcast_to(ankle, shape))          # foot in thigh
        K = np.broadcast_to(np.array([0.0, 0.0, -p.thigh_length_m]), shape + (3,))
        A = K + Rk @ np.array([0.0, 0.0, -p.shank_length_m])
        T = A + Rf @ np.array([p.toe_forward_m, 0.0, -p.ankle_height_m])
        L = A + Rf @ np.array([-p.heel_back_m, 0.0, -p.ankle_height_m])
        return {"knee": np.array(K), "ankle": A, "heel": L, "toe": T}

    def forward(self, hip: np.ndarray, R_thigh: np.ndarray, knee, ankle) -> dict[str, np.ndarray]:
        """World positions of every Fig. 1 point, vectorised over time.

        hip (N, 3) m; R_thigh (N, 3, 3) thigh → world; knee, ankle (N,) rad.
        Returns a dict of (N, 3) arrays for ``POINTS`` plus ``beam`` (N, 3), the
        unit beam direction in the world.
        """
        hip = np.asarray(hip, float)
        R_thigh = np.asarray(R_thigh, float)
        local = self.thigh_frame_points(knee, ankle)
        out = {"hip": hip}
        for k, v in local.items():
            out[k] = hip + np.einsum("...ij,...j->...i", R_thigh, v)
        out["imu"] = hip + R_thigh @ self.r_I
        out["lidar"] = hip + R_thigh @ self.r_L
        out["beam"] = R_thigh @ self.beam_thigh
        return out

    def forward_from_imu(self, q: np.ndarray, p_imu: np.ndarray, knee, ankle) -> dict[str, np.ndarray]:
        """Every point from the EKF state (q (N,4) IMU → world, IMU position (N,3))."""
        R_OI = quat_to_rot(np.asarray(q, float))
        R_thigh = R_OI @ self.R_TI.T
        hip = np.asarray(p_imu, float) - np.einsum("...ij,j->...i", R_thigh, self.r_I)
        return self.forward(hip, R_thigh, knee, ankle)

    def planar(self, thigh_angle, hip_height, knee, ankle, hip_x=0.0) -> dict[str, np.ndarray]:
        """Sagittal-plane forward kinematics: every point as (..., 3) with y = 0."""
        th = np.asarray(thigh_angle, float)
        hip = np.stack(np.broadcast_arrays(np.asarray(hip_x, float) + 0 * th, 0 * th,
                                           np.asarray(hip_height, float) + 0 * th), axis=-1)
        return self.forward(hip, rot_y(-th), knee, ankle)

    def imu_pose_from_hip(self, hip: np.ndarray, R_thigh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """EKF state (q, p) for a thigh pose: inverse of :meth:`forward_from_imu`."""
        R_OI = R_thigh @ self.R_TI
        return rot_to_quat(R_OI), hip + R_thigh @ self.r_I

    # -- IMU-frame point offsets c(θk, θa), so that point = p + R_OI c
    def imu_frame_point(self, name: str, knee: float, ankle: float) -> np.ndarray:
        """Offset of a point from the IMU origin, in IMU coordinates."""
        if name == "hip":
            return self.hip_in_imu
        if name == "lidar":
            return self.lidar_in_imu
        if name == "imu":
            return np.zeros(3)
        local = self.thigh_frame_points(knee, ankle)[name]
        return self.R_TI.T @ (local - self.r_I)

    def point_and_jacobian(self, name: str, q: np.ndarray, p_imu: np.ndarray, knee: float, ankle: float):
        """World point and its Jacobian (3, 10) w.r.t. the EKF state [q, p, v] (eqs. 12, 18–20)."""
        c = self.imu_frame_point(name, knee, ankle)
        R = quat_to_rot(q)
        J = np.zeros((3, 10))
        J[:, 0:4] = drot_vec_dq(q, c)
        J[:, 4:7] = np.eye(3)
        return p_imu + R @ c, J

    def gravity_direction(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h1 of eq. 8: the third row of R_OI(q) (world up in IMU coordinates), and ∂/∂x (3, 10)."""
        R = quat_to_rot(q)
        w, x, y, z = q
        # third row = [2(xz − wy), 2(yz + wx), w² − x² − y² + z²]
        J = np.zeros((3, 10))
        J[0, 0:4] = 2 * np.array([-y, z, -w, x])
        J[1, 0:4] = 2 * np.array([x, w, z, y])
        J[2, 0:4] = 2 * np.array([w, -x, -y, z])
        return R[2].copy(), J

    def lidar_length(self, q: np.ndarray, p_imu: np.ndarray) -> tuple[float, np.ndarray]:
        """h2 of eq. 10: beam length ℓ to the ground plane z = 0, and ∂ℓ/∂x (10,).

        ℓ solves (Lid0 + ℓ d)_z = 0, so ℓ = −Lid0_z / d_z.  Returns ``inf`` and a
        zero Jacobian when the beam does not point down.
        """
        R = quat_to_rot(q)
        lid0_z = p_imu[2] + R[2] @ self.lidar_in_imu
        d_z = R[2] @ self.beam_in_imu
        J = np.zeros(10)
        if d_z >= -1e-6:
            return float("inf"), J
        ell = -lid0_z / d_z
        dlid0 = drot_vec_dq(q, self.lidar_in_imu)[2]
        dd = drot_vec_dq(q, self.beam_in_imu)[2]
        J[0:4] = -dlid0 / d_z + lid0_z / d_z ** 2 * dd
        J[6] = -1.0 / d_z
        return float(ell), J

    def lidar_length_world(self, lid0: np.ndarray, beam: np.ndarray) -> np.ndarray:
        """Beam length to the ground from world Lid0 and unit beam (vectorised); inf if it points up."""
        lid0 = np.asarray(lid0, float)
        beam = np.asarray(beam, float)
        dz = beam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            ell = np.where(dz < -1e-6, -lid0[..., 2] / dz, np.inf)
        return ell

    # -- scalar fast path (one sample; the formulas of the vectorised methods above, tested equal to them)
    def _fast_init(self) -> None:
        """Constants of the scalar fast path, as tuples of floats (set by ``__post_init__``)."""
        def tf(a):
            return tuple(float(v) for v in np.ravel(a))
        self.R_TI9 = tf(self.R_TI)
        self.R_TI9_T = tf(self.R_TI.T)
        self.r_I3 = tf(self.r_I)
        self.r_L3 = tf(self.r_L)
        self.beam_thigh3 = tf(self.beam_thigh)
        self.hip_in_imu3 = tf(self.hip_in_imu)
        self.lidar_in_imu3 = tf(self.lidar_in_imu)
        self.beam_in_imu3 = tf(self.beam_in_imu)
        self.thigh_x_in_imu3 = tf(self.R_TI.T[:, 0])          # thigh x axis, IMU coordinates (yaw, eq. 17)
        self.femur_in_imu3 = tf(-self.R_TI.T[:, 2])           # hip → knee direction, IMU coordinates

    def imu_frame_points_fast(self, knee: float, ankle: float) -> dict[str, tuple]:
        """:meth:`LegModel.imu_frame_point` of knee, ankle, heel and toe for one (θk, θa), as 3-tuples.

        Thigh frame (:meth:`LegModel.thigh_frame_points`): knee K = (0, 0, −L_t), ankle A = K + R_y(θk)(0, 0, −L_s),
        toe / heel = A + R_y(θk) R_y(−θa) (toe_fwd or −heel_back, 0, −ankle_h); then c = R_TIᵀ (point − r_I).
        """
        p = self.params
        Lt, Ls, ah = p.thigh_length_m, p.shank_length_m, p.ankle_height_m
        sk, ck = math.sin(knee), math.cos(knee)
        f = knee - ankle                       # foot rotation in the thigh: R_y(θk) R_y(−θa) = R_y(θk − θa)
        sf, cf = math.sin(f), math.cos(f)
        ax, az = -Ls * sk, -Lt - Ls * ck
        tf, hb = p.toe_forward_m, p.heel_back_m
        r0, r1, r2 = self.r_I3
        Rt = self.R_TI9_T
        return {"knee": rot9_apply(Rt, (-r0, -r1, -Lt - r2)),
                "ankle": rot9_apply(Rt, (ax - r0, -r1, az - r2)),
                "heel": rot9_apply(Rt, (ax - cf * hb - sf * ah - r0, -r1, az + sf * hb - cf * ah - r2)),
                "toe": rot9_apply(Rt, (ax + cf * tf - sf * ah - r0, -r1, az - sf * tf - cf * ah - r2))}

    def world_points_fast(self, R, p, offsets: dict) -> dict[str, tuple]:
        """:meth:`forward_from_imu` for one sample from its IMU-frame offsets: every point p + R_OI c as a 3-tuple.

        ``R`` is R_OI as a ``quat_to_rot9`` 9-tuple, ``p`` the IMU position, ``offsets`` the knee, ankle, heel and
        toe offsets of :meth:`imu_frame_points_fast`; the hip and Lid0 (fixed on the thigh) and the IMU are added.
        """
        p0, p1, p2 = p
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
        out = {}
        for k, (c0, c1, c2) in (("knee", offsets["knee"]), ("ankle", offsets["ankle"]), ("heel", offsets["heel"]),
                                ("toe", offsets["toe"]), ("hip", self.hip_in_imu3), ("lidar", self.lidar_in_imu3)):
            out[k] = (p0 + r0 * c0 + r1 * c1 + r2 * c2, p1 + r3 * c0 + r4 * c1 + r5 * c2,
                      p2 + r6 * c0 + r7 * c1 + r8 * c2)
        out["imu"] = (p0, p1, p2)
        return out

    @staticmethod
    def sagittal_fast(c: float, s: float, v, origin=(0.0, 0.0, 0.0)) -> tuple:
        """origin + R_y(−θh) v for one thigh-frame vector v, given c = cos θh and s = sin θh: a point or
        direction of the thigh in the world when the thigh is planar (the rig's leg; :meth:`forward` at
        ``R_thigh = rot_y(−θh)``).  Python floats, summed left to right (origin first)."""
        v0, v1, v2 = v
        return (origin[0] + c * v0 - s * v2, origin[1] + v1, origin[2] + s * v0 + c * v2)

    def lidar_length_fast(self, q, R, p_z: float):
        """:meth:`LegModel.lidar_length` (eq. 10) from q, its ``quat_to_rot9`` R and the IMU height p_z.

        Returns (ℓ, ∂ℓ/∂q as a list of 4, ∂ℓ/∂p_z); (inf, None, 0.0) when the beam does not point down.
        """
        lid, d = self.lidar_in_imu3, self.beam_in_imu3
        lid0_z = p_z + R[6] * lid[0] + R[7] * lid[1] + R[8] * lid[2]
        d_z = R[6] * d[0] + R[7] * d[1] + R[8] * d[2]
        if d_z >= -1e-6:
            return math.inf, None, 0.0
        dl = drot_vec_dq_z(q, lid)
        dd = drot_vec_dq_z(q, d)
        k = lid0_z / (d_z * d_z)
        i = -1.0 / d_z
        return (-lid0_z / d_z,
                [i * dl[0] + k * dd[0], i * dl[1] + k * dd[1], i * dl[2] + k * dd[2], i * dl[3] + k * dd[3]], i)

    def thigh_angle_fast(self, R) -> float:
        """:func:`thigh_angle_from_rot` of the thigh R_OI R_TIᵀ, from R_OI as a ``quat_to_rot9`` 9-tuple."""
        f = rot9_apply(R, self.femur_in_imu3)
        return math.atan2(f[0], -f[2])


# ---------------------------------------------------------------- sagittal foot heights (eqs. 27–28)
#
# The toe or heel height of the planar leg, z = z_h − L_t cos θh − L_s cos s + f sin φ − a_h cos φ with
# s = θh − θk and φ = s + θa (:meth:`LegModel.planar`'s z, tested equal to it).  ``point_height`` and
# ``point_height_grad`` are the reference; ``foot_heights*`` / ``foot_thigh_grads`` evaluate both points
# sharing the trigonometry (the planner's cycle), tests/planning/test_fast_paths.py checks them equal.

def foot_offset(p: LegParams, point: str) -> float:
    """f of a foot point: toe_forward for the toe, −heel_back for the heel."""
    if point == "toe":
        return p.toe_forward_m
    if point == "heel":
        return -p.heel_back_m
    raise ValueError(f"unknown contact point {point!r}; expected 'toe' or 'heel'")


def point_height(p: LegParams, thigh, hip_h, knee, ankle, point: str) -> np.ndarray:
    """Height z (m) of the toe or heel above the ground, vectorised."""
    f = foot_offset(p, point)
    s = np.asarray(thigh) - np.asarray(knee)
    phi = s + np.asarray(ankle)
    return (np.asarray(hip_h) - p.thigh_length_m * np.cos(thigh) - p.shank_length_m * np.cos(s)
            + f * np.sin(phi) - p.ankle_height_m * np.cos(phi))


def point_height_grad(p: LegParams, thigh, hip_h, knee, ankle, point: str):
    """(∂z/∂θk, ∂z/∂θa, ∂z/∂θh); ∂z/∂z_h = 1."""
    f = foot_offset(p, point)
    thigh = np.asarray(thigh, float)
    s = thigh - np.asarray(knee)
    phi = s + np.asarray(ankle)
    dphi = f * np.cos(phi) + p.ankle_height_m * np.sin(phi)      # ∂/∂φ of the foot terms
    dz_ds = p.shank_length_m * np.sin(s) + dphi
    dz_dknee = -dz_ds
    dz_dankle = dphi
    dz_dthigh = p.thigh_length_m * np.sin(thigh) + dz_ds
    return dz_dknee, dz_dankle, dz_dthigh


def foot_heights(p: LegParams, thigh, hip_h, knee, ankle) -> tuple[np.ndarray, np.ndarray]:
    """(z_toe, z_heel): :func:`point_height` of both points, the shared terms computed once (same values)."""
    s = thigh - knee
    phi = s + ankle
    pre = (hip_h - p.thigh_length_m * np.cos(thigh)) - p.shank_length_m * np.cos(s)
    sp = np.sin(phi)
    ac = p.ankle_height_m * np.cos(phi)
    return (pre + p.toe_forward_m * sp) - ac, (pre + (-p.heel_back_m) * sp) - ac


def foot_heights_grads(p: LegParams, thigh, hip_h, knee, ankle):
    """Toe and heel heights with their ∂z/∂θk, ∂z/∂θa (:func:`point_height`, :func:`point_height_grad`
    for both points, same values): ((z, gk, ga) toe, (z, gk, ga) heel)."""
    s = thigh - knee
    phi = s + ankle
    pre = (hip_h - p.thigh_length_m * np.cos(thigh)) - p.shank_length_m * np.cos(s)
    sp = np.sin(phi)
    cp = np.cos(phi)
    ac = p.ankle_height_m * cp
    ahs = p.ankle_height_m * sp
    lss = p.shank_length_m * np.sin(s)
    out = []
    for f in (p.toe_forward_m, -p.heel_back_m):
        dphi = f * cp + ahs
        out.append(((pre + f * sp) - ac, -(lss + dphi), dphi))
    return out[0], out[1]


def foot_thigh_grads(p: LegParams, thigh, knee, ankle) -> tuple[np.ndarray, np.ndarray]:
    """∂z/∂θh of toe and heel (:func:`point_height_grad`'s third output for both points, same values)."""
    thigh = np.asarray(thigh, float)
    s = thigh - knee
    phi = s + ankle
    cp = np.cos(phi)
    ahs = p.ankle_height_m * np.sin(phi)
    lss = p.shank_length_m * np.sin(s)
    lts = p.thigh_length_m * np.sin(thigh)
    return lts + (lss + (p.toe_forward_m * cp + ahs)), lts + (lss + ((-p.heel_back_m) * cp + ahs))
