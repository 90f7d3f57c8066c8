"""The simulated rig: a pybullet prosthesis (DIRECT, 1 kHz) worn by a simulated user.

``RigSimulator`` is a pure, deterministic object (seeded; no I/O, no clock):
call :meth:`RigSimulator.step` once per millisecond with the joint command and
read its state, gait events and trips.  The acquisition node wraps it.

Swing (full dynamics in pybullet)
---------------------------------
The thigh is driven kinematically by the user model: each millisecond the
fixed base of the URDF (the thigh, origin at the hip) is placed at the user's
thigh angle and hip height (minus the trip-elicitation drop), advancing
forwards at walking speed.  Knee and ankle are torque-driven joints: a PD law
tracks the commanded angle and velocity through torque limits, velocity
limits and the URDF's hard stops, with the shank and foot masses under
gravity, so tracking is imperfect.  The foot touches the ground through real
pybullet contact (a capsule sole from heel to toe).  Not modelled: the
inertial torques on the shank from the thigh's acceleration (the base is
placed, not accelerated), which makes tracking somewhat better than on a
real leg.

Stance (the foot is the base of the chain)
------------------------------------------
From landing to the user's toe-off the foot does not move on the ground, and
the rest of the leg is solved around it.  The user still sets the thigh angle
exactly; the prosthesis' stance behaviour sets the joints:

* loading: the foot rolls about the landing point (heel, or toe after a toe
  strike) to flat in ``rig.loading_s``, the knee blending from its landing
  angle;
* the stance knee follows a stance-controller set-point (landing angle →
  ``rig.loading_knee_deg`` of loading-response flexion → ``rig.midstance_knee_deg``
  → the toe-off flexion over the heel rise) and, being compliant under the
  user's weight, gives way towards the flexion that puts the hip at the
  user's height — a regularised least-squares trade-off
  (``rig.stance_knee_reg_m_per_rad``), limited to 0–60°;
* pre-swing: the heel rises, rolling about the toe, towards the push-off
  ankle angle ``rig.toeoff_ankle_deg`` at toe-off; the knee keeps solving the
  hip height, so the hip follows the user's height through pre-swing too.

The hip position then *follows from the kinematics* of the planted leg
(LegModel, vectorised over the stance), so the hip is never where the leg
cannot put it, and heel/toe never slide or sink: each stance sample keeps the
pivot point fixed, and the pivot only changes (heel → toe) while the foot is
flat with both on the ground.  This is why stance is physically consistent
even though pybullet does not integrate it: the constraint "foot fixed" is
imposed exactly, and the only free variable the user controls in stance (the
thigh angle) is the one a real user controls.  The hip height mismatch
between the user's model and the leg is blended out over 150 ms in swing.
(Tracking the user's height exactly would be ill-conditioned: near a straight
shank the height hardly depends on the knee, and the hip would be whipped
back and forth; the set-point keeps the knee, and so the hip, smooth.)
The stance ground reaction force is m (g + hip acceleration), shared with the
other leg in double support (ramped over ``rig.double_support_s``).

Fitting
-------
A prosthetist sets the pylon length to the user.  The rig does the same once
per user: it shifts the user's hip height by one constant
(``hip_fit_offset_m``) so that at the first stride's mid-stance — single
support on the prosthesis side, where a user's hip height *is* the stance
leg's length — the flat-footed leg with ``rig.midstance_knee_deg`` of knee
flexion reaches the user's hip.  Recorded hip heights are biased high around
heel strike (double support is averaged between the legs, and the angle
offsets of IMU recordings add up), so the user also lowers the pelvis over
the last ``rig.terminal_swing_frac`` of the swing by however much the heel,
in the nominal landing pose (knee 2°, ankle −5°), would otherwise stay above
the ground at heel strike (plus ``rig.heel_preload_m``).  That correction
depends only on the user's trajectory and the leg, never on the controller.

Trips (the truth detector, independent of every controller)
-----------------------------------------------------------
In swing, after the foot has first cleared the ground (or 60 ms), any contact
with normal force above ``rig.contact_force_n`` is a contact episode.  Before
the landing window (``rig.landing_window_frac`` of the user's swing) an
episode is a ``scuff`` (published when it ends, with its impulse and the
first foot point that touched).  The first contact in the window is the
landing: on the toe it is a ``toe_strike`` (a trip, with the impulse of the
landing episode so far); on the heel it is a normal ``heel_strike``.  An
episode before the window that lasts ``rig.catch_s`` is not a brush but a
catch: the swing ends there, prematurely — a ``toe_strike`` if the toe caught
(the paper's large-knee-flexion landing).  If the user's swing is over and the foot is still in the air, the user lowers onto
the prosthesis (thigh held, hip descending) until it lands.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from services.acquisition.gait_model import RIG_HZ, Stride, StrideSource, smoothstep
from services.acquisition.trip_elicitation import NO_DROP, HipDrop, TripElicitation
from services.common.knobs import Configurable, knob
from services.common.leg_model import LegModel, LegParams
from services.common.urdf import link_indices, write_leg_urdf
from services.common.safety import CommandLimiter

DT = 1.0 / RIG_HZ
G = 9.81
CONTROLLERS = ("minjerk", "reactive", "ab")


@dataclass(frozen=True)
class RigParams(Configurable):
    """The simulated rig (keys ``rig.*``; the walking speed is ``gait.speed_m_s``)."""

    knee_kp: float = knob("rig.knee_kp")     # N·m/rad
    knee_kd: float = knob("rig.knee_kd")     # N·m·s/rad
    ankle_kp: float = knob("rig.ankle_kp")
    ankle_kd: float = knob("rig.ankle_kd")
    knee_torque_nm: float = knob("rig.knee_torque_nm")
    ankle_torque_nm: float = knob("rig.ankle_torque_nm")
    knee_vel_rad_s: float = knob("rig.knee_vel_rad_s")
    ankle_vel_rad_s: float = knob("rig.ankle_vel_rad_s")
    body_mass_kg: float = knob("rig.body_mass_kg")
    friction: float = knob("rig.friction")
    landing_window_frac: float = knob("rig.landing_window_frac")
    heel_preload_m: float = knob("rig.heel_preload_m")
    impact_s: float = knob("rig.impact_s")
    midstance_knee_deg: float = knob("rig.midstance_knee_deg")
    terminal_swing_frac: float = knob("rig.terminal_swing_frac")
    loading_s: float = knob("rig.loading_s")
    loading_knee_deg: float = knob("rig.loading_knee_deg")
    loading_knee_s: float = knob("rig.loading_knee_s")
    stance_knee_reg_m_per_rad: float = knob("rig.stance_knee_reg_m_per_rad")
    toeoff_ankle_deg: float = knob("rig.toeoff_ankle_deg")
    heel_rise_frac: float = knob("rig.heel_rise_frac")
    double_support_s: float = knob("rig.double_support_s")
    contact_force_n: float = knob("rig.contact_force_n")
    catch_s: float = knob("rig.catch_s")
    walking_speed_m_s: float = knob("gait.speed_m_s")
    controller: str = knob("rig.controller")
    user_thigh_offset_deg: float = knob("gait.thigh_offset_deg")   # added to a CSV user's thigh angle


@dataclass
class Event:
    t: float
    kind: str          # toe_off, heel_strike, toe_strike, stance_anchor
    swing: int
    controller: str


@dataclass
class Trip:
    t: float
    swing: int
    controller: str
    kind: str          # scuff, toe_strike
    point: str         # toe, heel
    impulse_ns: float
    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass
class _Episode:
    t0: float
    point: str
    position: list[float]
    impulse: float = 0.0
    quiet: int = 0


def _quat_y(angle: float) -> list[float]:
    """pybullet (x, y, z, w) of R_y(angle)."""
    return [0.0, math.sin(0.5 * angle), 0.0, math.cos(0.5 * angle)]


class RigSimulator:
    """The prosthesis on a simulated user; deterministic for ``seed``."""

    def __init__(self, source: StrideSource, params: RigParams | None = None, *,
                 leg: LegParams | None = None, elicitation: TripElicitation | None = None,
                 seed: int = 0, limiter: CommandLimiter | None = None):
        self.p = params or RigParams()
        if self.p.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.p.controller!r}")
        self.leg = leg or LegParams()
        self.model = LegModel(self.leg)
        self.source = source
        self.elicitation = elicitation
        self.rng = np.random.default_rng([seed, 17])
        self.limiter = limiter or CommandLimiter()
        self._pb_setup()
        if self.p.user_thigh_offset_deg and hasattr(source, "thigh_offset_rad"):
            source.thigh_offset_rad = math.radians(self.p.user_thigh_offset_deg)

        self.t = 0.0
        self.step_index = 0
        self.swing_index = 0                 # swings completed + current
        self.phase = "stance"
        self.controller = self._draw_controller()   # of the current (or last) swing
        self.next_controller = self.controller        # drawn during each stance, applied at toe-off
        self.events: list[Event] = []
        self.trips: list[Trip] = []
        self.last_stance_s: float | None = None
        self.swing_time = 0.0
        self.drop = NO_DROP
        self.counts = {"swings": 0, "trips": 0, "scuffs": 0, "toe_strikes": 0, "tripped_swings": 0}

        self.stride: Stride = source.next_stride()
        self.next_stride: Stride = source.next_stride()
        self.k = 0
        self.hip_fit_offset_m = self._fit_offset(self.stride)

        # Truth, updated every step: plain floats and lists, as the 1 kHz loop is Python-bound.
        self.hip = [0.0, 0.0, 0.0]
        self.thigh = 0.0
        self.thigh_vel = 0.0
        self.thigh_acc = 0.0
        self.hip_vel = [0.0, 0.0, 0.0]
        self.hip_acc = [0.0, 0.0, 0.0]
        self.knee = self.ankle = self.knee_vel = self.ankle_vel = 0.0
        self.points: dict[str, list] = {}
        self.grf = [0.0, 0.0, 0.0]
        self.command = (0.0, 0.0, 0.0, 0.0)

        k0, a0 = math.radians(2.0), math.radians(-5.0)
        th0 = float(self.stride.thigh[0])
        rel = self.model.planar(th0, 0.0, k0, a0)
        heel = np.array([0.0, 0.0, 0.0])
        hip0 = heel - rel["heel"]
        self._begin_stance(hip0, th0, k0, a0, 0.0, 0.0, pivot="heel", pivot_pos=heel, impact=False)
        self._apply_stance_sample()

    # ------------------------------------------------------------ setup
    def _pb_setup(self) -> None:
        c = self.cid = pb.connect(pb.DIRECT)
        pb.setTimeStep(DT, physicsClientId=c)
        pb.setGravity(0, 0, -G, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSolverIterations=20, deterministicOverlappingPairs=1, physicsClientId=c)
        self.plane = pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c),
                                        physicsClientId=c)
        path = write_leg_urdf(self.leg, knee_effort_nm=self.p.knee_torque_nm, ankle_effort_nm=self.p.ankle_torque_nm,
                              knee_vel_rad_s=self.p.knee_vel_rad_s, ankle_vel_rad_s=self.p.ankle_vel_rad_s)
        try:
            self.body = pb.loadURDF(path, [0, 0, 1], useFixedBase=True, physicsClientId=c)
        finally:
            os.unlink(path)
        idx = link_indices(self.body, c)
        self.KJ, self.AJ = idx["shank"], idx["foot"]
        self.link_ids = [idx["shank"], idx["foot"], idx["heel"], idx["toe"]]
        self.foot_link = idx["foot"]
        pb.setJointMotorControlArray(self.body, [self.KJ, self.AJ], pb.VELOCITY_CONTROL, forces=[0.0, 0.0],
                                     physicsClientId=c)
        for link in (-1, self.KJ, self.AJ):
            pb.changeDynamics(self.body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                              lateralFriction=self.p.friction, physicsClientId=c)
        pb.changeDynamics(self.plane, -1, lateralFriction=self.p.friction, physicsClientId=c)

    def close(self) -> None:
        if self.cid is not None:
            pb.disconnect(self.cid)
            self.cid = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def _fit_offset(self, s: Stride) -> float:
        # Mid-stance is single support on the prosthesis side, where a user's hip height
        # is the stance leg's length: fit there, with the foot flat and the knee slightly flexed.
        i = int(np.argmin(np.abs(s.thigh[:s.n_stance])))
        th = float(s.thigh[i])
        k = math.radians(self.p.midstance_knee_deg)
        rel = self.model.planar(th, 0.0, k, k - th)
        return -float(rel["heel"][2]) - float(s.hip[i])

    def _landing_gap(self, thigh_end: float, hip_end: float) -> float:
        """How far above the ground the heel would be at the user's heel strike in the nominal landing pose."""
        rel = self.model.planar(thigh_end, 0.0, math.radians(2.0), math.radians(-5.0))
        return hip_end + float(rel["heel"][2]) + self.p.heel_preload_m

    def _draw_controller(self) -> str:
        if self.p.controller == "ab":
            return "minjerk" if self.rng.random() < 0.5 else "reactive"
        return self.p.controller

    # ------------------------------------------------------------ user timeline
    def _user_window(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Thigh (rad) and fitted hip height (m) for the next n user samples from k.

        A stance or swing never spans more than the rest of this stride and the next
        one's stance, so one stride of lookahead is enough.
        """
        th = np.concatenate([self.stride.thigh[self.k:], self.next_stride.thigh])
        hp = np.concatenate([self.stride.hip[self.k:], self.next_stride.hip])
        if len(th) < n:
            raise RuntimeError(f"user window of {n} samples exceeds the lookahead ({len(th)})")
        return th[:n], hp[:n] + self.hip_fit_offset_m

    def _advance_user(self) -> None:
        self.k += 1
        if self.k >= self.stride.n:
            self.stride, self.next_stride = self.next_stride, self.source.next_stride()
            self.k = 0

    # ------------------------------------------------------------ stance
    def _begin_stance(self, hip0, th0, knee0, ankle0, hip_vx, hip_vz, pivot: str, pivot_pos, impact: bool = True):
        """Plan the whole stance (landing → user's toe-off) on the planted foot, vectorised.

        ``impact=False`` (the session's first stance): the user is already walking, so the hip starts with
        the planted leg's own velocity; blending from the (unknown, zero) velocity passed in would throw the
        hip from rest to walking speed in ``rig.impact_s`` — up to 10 g at the thigh IMU in the first 50 ms,
        which is what the EKF then initialised its tilt from (issue 14)."""
        p, m = self.p, self.model
        n = (self.stride.n_stance - self.k) if self.k < self.stride.n_stance else \
            (self.stride.n - self.k) + self.next_stride.n_stance
        n = max(n, 50)
        th, zt = self._user_window(n)
        t = np.arange(n) * DT
        # The hip height target starts at the landing height and blends to the user's.
        r = ((hip0[2] - zt[0]) + (hip_vz - (zt[1] - zt[0]) * RIG_HZ) * t) * (1 - smoothstep(t / 0.15))
        zt = zt + r
        phi0 = th0 - knee0 + ankle0
        # Pre-swing: the ankle pushes off to rig.toeoff_ankle_deg, the toe on the ground, and the
        # knee flexion (20–55°) that puts the hip at the user's height at toe-off sets the heel rise.
        a_to = math.radians(p.toeoff_ankle_deg)
        kts = np.radians(np.linspace(20.0, 55.0, 71))
        toe = m.planar(th[-1], 0.0, kts, np.full_like(kts, a_to))["toe"]
        k_to = float(kts[np.argmin(np.abs(-toe[:, 2] - zt[-1]))])
        phi_off = th[-1] - k_to + a_to
        n_load = int(round(p.loading_s * RIG_HZ))
        n_rise = max(int(round(p.heel_rise_frac * n)), 20)
        n_ho = max(n - n_rise, min(n_load, n - 20))
        idx = np.arange(n)
        u_load = smoothstep(t / p.loading_s)
        u_rise = smoothstep((idx - n_ho) / max(n - 1 - n_ho, 1))
        phi = phi0 * (1 - u_load) + phi_off * u_rise
        use_toe = (idx >= n_ho) | ((pivot == "toe") & (idx < n_load))
        # The compliant stance knee.  Its reference is the stance controller's set-point
        # (landing angle → rig.loading_knee_deg of loading-response flexion → the mid-stance
        # flexion → the toe-off flexion over the heel rise); under the user's weight it gives
        # way towards the flexion that puts the hip at the user's height:
        #     min_k (z_hip(k) − z_user)² + λ² (k − k_ref)²,   λ = rig.stance_knee_reg_m_per_rad.
        # Near a straight shank the height hardly depends on the knee and the reference
        # dominates, so the hip moves smoothly instead of being whipped back and forth.
        k_lr, k_ms = math.radians(p.loading_knee_deg), math.radians(p.midstance_knee_deg)
        n_lr = int(min(max(round(p.loading_knee_s * RIG_HZ), 2), max(n_ho - 1, 2)))
        s1 = smoothstep(idx / n_lr)
        s2 = smoothstep((idx - n_lr) / max(n_ho - n_lr, 1))
        k_ref = knee0 + (k_lr - knee0) * s1
        k_ref = k_ref + (k_ms - k_ref) * s2
        k_ref = k_ref + (k_to - k_ref) * u_rise
        sth, cth = np.sin(th), np.cos(th)

        # The ankle has its range of motion in stance too: at a stop the foot rolls instead
        # (past full dorsiflexion the heel lifts, past full plantarflexion the toe does), so
        # the foot pitch actually reached, and with it the pivot, depend on the knee.
        a_lo, a_hi = self.limiter.ankle.lo, self.limiter.ankle.hi

        def foot(knee_):
            ankle_ = np.clip(phi - th + knee_, a_lo, a_hi)
            pitch = th - knee_ + ankle_
            return ankle_, (pitch < -1e-9) | ((np.abs(pitch) <= 1e-9) & use_toe)

        def hip_above_pivot(knee_):
            ankle_, on_toe = foot(knee_)
            loc = m.thigh_frame_points(knee_, ankle_)
            piv = np.where(on_toe[:, None], loc["toe"], loc["heel"])
            return -(piv[:, 0] * sth + piv[:, 2] * cth)      # z row of the thigh's R_y(−θh)

        lam2 = p.stance_knee_reg_m_per_rad ** 2
        k_hi = max(math.radians(60.0), knee0 + 0.05)
        k_sol = k_ref.copy()
        for _ in range(4):           # Gauss–Newton; the cost is a sum of squares
            z0 = hip_above_pivot(k_sol)
            dz = (hip_above_pivot(k_sol + 1e-4) - z0) / 1e-4
            step = ((z0 - zt) * dz + lam2 * (k_sol - k_ref)) / (dz * dz + lam2)
            k_sol = np.clip(k_sol - step, 0.0, k_hi)
        knee = k_sol
        ankle, on_toe = foot(knee)
        rel = m.planar(th, 0.0, knee, ankle)
        # Pivots: the landing point, and the other end of the (straight) sole, which touches
        # the ground exactly when the foot is flat — the only moment the pivot changes.
        sole = np.array([self.leg.heel_back_m + self.leg.toe_forward_m, 0.0, 0.0])
        P = np.array(pivot_pos, float)
        P[2] = 0.0
        P_heel, P_toe = (P, P + sole) if pivot == "heel" else (P - sole, P)
        hip = hip_leg = np.where(on_toe[:, None], P_toe - rel["toe"], P_heel - rel["heel"])
        # Heel-strike impact: the user's momentum is not stopped in a millisecond.  The hip keeps
        # its swing velocity and meets the planted leg's kinematics over rig.impact_s, the
        # difference taken up by the heel cushion and socket (≤ ~1 cm), so the hip is C¹ and
        # the thigh IMU feels the impact as a short acceleration pulse (2–4 g), as real IMUs do.
        if impact and p.impact_s > 0 and n > 2:
            v_nat = (hip[1] - hip[0]) * RIG_HZ
            dv = np.array([hip_vx - v_nat[0], 0.0, hip_vz - v_nat[2]])
            hip = hip + dv * (t * (1 - smoothstep(t / p.impact_s)))[:, None]
        pts = {k: hip_leg + v for k, v in rel.items() if k in ("ankle", "heel", "toe")}
        pts["knee"] = hip + rel["knee"]       # the thigh is rigid; the compliance is below the knee
        pts["hip"] = hip
        hv = np.gradient(hip, DT, axis=0)
        ha = np.gradient(hv, DT, axis=0)
        share = smoothstep(t / p.double_support_s) * (1 - smoothstep((t - (n * DT - p.double_support_s)) / p.double_support_s))
        grf = np.zeros((n, 3))
        grf[:, 0] = p.body_mass_kg * ha[:, 0] * share
        grf[:, 2] = p.body_mass_kg * (G + ha[:, 2]) * share
        self._st = {
            "n": n, "i": 0, "thigh": th, "thigh_vel": np.gradient(th, DT), "knee": knee, "ankle": ankle,
            "knee_vel": np.gradient(knee, DT), "ankle_vel": np.gradient(ankle, DT), "hip_vel": hv,
            "hip_acc": ha, "grf": grf, "pts": pts, "n_anchor": min(n_load, n - 1),
        }
        self._st["thigh_acc"] = np.gradient(self._st["thigh_vel"], DT)
        S = self._st
        self._st["rows"] = list(zip(th.tolist(), S["thigh_vel"].tolist(), S["thigh_acc"].tolist(), knee.tolist(),
                                    ankle.tolist(), S["knee_vel"].tolist(), S["ankle_vel"].tolist(), hip.tolist(),
                                    hv.tolist(), ha.tolist(), grf.tolist(), pts["knee"].tolist(), pts["ankle"].tolist(),
                                    pts["heel"].tolist(), pts["toe"].tolist()))
        self.phase = "stance"
        self._stance_start_t = self.t

    def _apply_stance_sample(self) -> None:
        st = self._st
        i = min(st["i"], st["n"] - 1)
        (self.thigh, self.thigh_vel, self.thigh_acc, self.knee, self.ankle, self.knee_vel, self.ankle_vel,
         self.hip, self.hip_vel, self.hip_acc, self.grf, knee_p, ankle_p, heel_p, toe_p) = st["rows"][i]
        self.points = {"hip": self.hip, "knee": knee_p, "ankle": ankle_p, "heel": heel_p, "toe": toe_p}
        c = self.cid
        pb.resetBasePositionAndOrientation(self.body, self.hip, _quat_y(-self.thigh), physicsClientId=c)
        pb.resetJointState(self.body, self.KJ, self.knee, self.knee_vel, physicsClientId=c)
        pb.resetJointState(self.body, self.AJ, self.ankle, self.ankle_vel, physicsClientId=c)

    # ------------------------------------------------------------ swing
    def _begin_swing(self) -> None:
        p = self.p
        s = self.stride
        n_user = s.n - s.n_stance
        user_swing_s = n_user * DT
        self.drop = self.elicitation.draw(user_swing_s) if self.elicitation is not None else NO_DROP
        tail = 500
        n = n_user + tail
        th_u, z_u = self._user_window(n_user)
        t = np.arange(n) * DT
        # After the user's swing: thigh coasts to rest, hip lowers onto the prosthesis.
        v_end = (th_u[-1] - th_u[-2]) * RIG_HZ
        tt = np.maximum(t - (n_user - 1) * DT, 0.0)
        th = np.concatenate([th_u, np.zeros(tail)])
        th[n_user:] = th_u[-1] + v_end * 0.05 * (1 - np.exp(-tt[n_user:] / 0.05))
        zv_end = (z_u[-1] - z_u[-2]) * RIG_HZ
        z = np.concatenate([z_u, np.zeros(tail)])
        descent = np.where(tt < 0.15, tt ** 3 / 0.15 * 1.0, 0.15 ** 2 + 3 * 0.15 * (tt - 0.15)) * 0.3 / (3 * 0.15)
        z[n_user:] = z_u[-1] + zv_end * 0.05 * (1 - np.exp(-tt[n_user:] / 0.05))
        z = z - descent
        # Terminal-swing fitting: the user's pelvis comes down to meet the ground at heel strike.
        gap = max(self._landing_gap(float(th_u[-1]), float(z_u[-1])), 0.0)
        u_term = (t / user_swing_s - (1 - p.terminal_swing_frac)) / p.terminal_swing_frac
        z = z - gap * smoothstep(u_term)
        # Blend from the stance leg's hip (position and velocity) to the user's over 150 ms.
        z0, vz0 = float(self.hip[2]), float(self.hip_vel[2])
        r = ((z0 - z[0]) + (vz0 - (z[1] - z[0]) * RIG_HZ) * t) * (1 - smoothstep(t / 0.15))
        z = z + r - self.drop(t)
        vx0, vw = float(self.hip_vel[0]), p.walking_speed_m_s
        tau = 0.15
        x = float(self.hip[0]) + vw * t + (vx0 - vw) * tau * (1 - np.exp(-t / tau))
        vx = vw + (vx0 - vw) * np.exp(-t / tau)
        ax = -(vx0 - vw) / tau * np.exp(-t / tau)
        vz = np.gradient(z, DT)
        thv = np.gradient(th, DT)
        self._sw = {"n": n, "n_user": n_user, "i": -1, "thigh": th, "thigh_vel": thv,
                    "thigh_acc": np.gradient(thv, DT), "x": x, "z": z, "vx": vx, "vz": vz,
                    "ax": ax, "az": np.gradient(vz, DT), "user_swing_s": user_swing_s}
        for k in ("thigh", "thigh_vel", "thigh_acc", "x", "z", "vx", "vz", "ax", "az"):
            self._sw[k] = np.asarray(self._sw[k], float).tolist()
        self.phase = "swing"
        self.controller = self.next_controller
        self.swing_index += 1
        self.counts["swings"] += 1
        self.swing_time = 0.0
        self._swing_tripped = False
        self._episode: _Episode | None = None
        self._cleared = False
        self.last_stance_s = self.t - self._stance_start_t
        self.limiter.reset(self.knee, self.ankle)
        self.events.append(Event(self.t, "toe_off", self.swing_index, self.controller))

    def _contact(self, cps):
        """(normal force N, point 'toe'/'heel', world position) of the foot–ground contact, or None."""
        f, best, pos = 0.0, -1.0, None
        for cp in cps:
            fn = cp[9]
            f += fn
            if fn > best:
                best, pos = fn, cp[5]
        if f < self.p.contact_force_n:
            return None
        # Which end of the sole: the contact's position along the heel→toe line.
        heel, toe = self.points["heel"], self.points["toe"]
        ax_, az_ = toe[0] - heel[0], toe[2] - heel[2]
        u = ((pos[0] - heel[0]) * ax_ + (pos[2] - heel[2]) * az_) / (ax_ * ax_ + az_ * az_)
        point = "toe" if u > 0.5 else "heel"
        return f, point, list(pos)

    def _swing_step(self, command) -> None:
        sw, p, c = self._sw, self.p, self.cid
        i = sw["i"] = min(sw["i"] + 1, sw["n"] - 1)
        self.swing_time = i * DT
        if 0 < i < sw["n_user"]:
            self._advance_user()
        self.thigh = float(sw["thigh"][i])
        self.thigh_vel = float(sw["thigh_vel"][i])
        self.thigh_acc = float(sw["thigh_acc"][i])
        self.hip = [sw["x"][i], 0.0, sw["z"][i]]
        self.hip_vel = [sw["vx"][i], 0.0, sw["vz"][i]]
        self.hip_acc = [sw["ax"][i], 0.0, sw["az"][i]]
        pb.resetBasePositionAndOrientation(self.body, self.hip, _quat_y(-self.thigh), physicsClientId=c)
        if callable(command):
            command = command(self.swing_time)
        if command is None:
            command = (self.knee, 0.0, self.ankle, 0.0)
        cmd = self.limiter.apply(*command)
        self.command = (cmd.knee, cmd.knee_vel, cmd.ankle, cmd.ankle_vel)
        # The joint state read after the last step (or set at toe-off) is still current.
        qk, vk, qa, va = self.knee, self.knee_vel, self.ankle, self.ankle_vel
        tk = self._torque(p.knee_kp * (cmd.knee - qk) + p.knee_kd * (cmd.knee_vel - vk), vk,
                          p.knee_torque_nm, p.knee_vel_rad_s)
        ta = self._torque(p.ankle_kp * (cmd.ankle - qa) + p.ankle_kd * (cmd.ankle_vel - va), va,
                          p.ankle_torque_nm, p.ankle_vel_rad_s)
        pb.setJointMotorControlArray(self.body, [self.KJ, self.AJ], pb.TORQUE_CONTROL, forces=[tk, ta],
                                     physicsClientId=c)
        pb.stepSimulation(physicsClientId=c)
        (qk, vk, _, _), (qa, va, _, _) = pb.getJointStates(self.body, [self.KJ, self.AJ], physicsClientId=c)
        self.knee, self.knee_vel, self.ankle, self.ankle_vel = qk, vk, qa, va
        ls = pb.getLinkStates(self.body, self.link_ids, computeForwardKinematics=1, physicsClientId=c)
        self.points = {"hip": self.hip, "knee": list(ls[0][4]), "ankle": list(ls[1][4]),
                       "heel": list(ls[2][4]), "toe": list(ls[3][4])}
        cps = pb.getContactPoints(self.body, self.plane, physicsClientId=c)
        contact = self._contact(cps) if cps else None
        self.grf = self._contact_force(cps).tolist() if contact is not None else [0.0, 0.0, 0.0]
        if not self._cleared:
            low = min(self.points["heel"][2], self.points["toe"][2])
            self._cleared = (low > 0.002 and contact is None) or self.swing_time >= 0.06
            if not self._cleared:
                return
        in_window = self.swing_time >= p.landing_window_frac * sw["user_swing_s"]
        ep = self._episode
        if contact is not None:
            f, point, pos = contact
            if ep is None:
                ep = self._episode = _Episode(self.t, point, pos)
            ep.impulse += f * DT
            ep.quiet = 0
            if in_window:
                self._land(ep)
            elif self.t - ep.t0 >= p.catch_s - 1e-9:
                # Not a brush but a catch: the foot is stuck on the ground, the swing is over.
                self._land(ep, caught=True)
            return
        if ep is not None:
            ep.quiet += 1
            if ep.quiet >= 5:
                self._trip(Trip(ep.t0, self.swing_index, self.controller, "scuff", ep.point, ep.impulse, ep.position))
                self._episode = None

    def _contact_force(self, cps) -> np.ndarray:
        f = np.zeros(3)
        for cp in cps:
            # Contact normal on B (the plane) points towards A (the foot); friction along its two directions.
            f += cp[9] * np.asarray(cp[7]) + cp[10] * np.asarray(cp[11]) + cp[12] * np.asarray(cp[13])
        return f

    @staticmethod
    def _torque(tau: float, vel: float, tmax: float, vmax: float) -> float:
        # At the velocity limit the drive can only brake.
        if vel > vmax and tau > 0:
            tau = 0.0
        elif vel < -vmax and tau < 0:
            tau = 0.0
        return min(max(tau, -tmax), tmax)

    def _trip(self, trip: Trip) -> None:
        self.trips.append(trip)
        self.counts["trips"] += 1
        self.counts["scuffs" if trip.kind == "scuff" else "toe_strikes"] += 1
        if not self._swing_tripped:
            self._swing_tripped = True
            self.counts["tripped_swings"] += 1

    def _land(self, ep: _Episode, caught: bool = False) -> None:
        point = ep.point
        # A scuff that began before the window and dragged into it is still a scuff; a premature
        # catch is a toe strike if the toe caught, else a scuff that ended the swing on the heel.
        began_early = ep.t0 < self.t - 1e-9 and (ep.t0 - (self.t - self.swing_time)) < \
            self.p.landing_window_frac * self._sw["user_swing_s"]
        if (began_early and not caught) or (caught and point == "heel"):
            self._trip(Trip(ep.t0, self.swing_index, self.controller, "scuff", ep.point, ep.impulse, ep.position))
        kind = "toe_strike" if point == "toe" else "heel_strike"
        if kind == "toe_strike":
            self._trip(Trip(self.t, self.swing_index, self.controller, "toe_strike", "toe", ep.impulse,
                            list(self.points["toe"])))
        self.events.append(Event(self.t, kind, self.swing_index, self.controller))
        self.landing_knee = self.knee
        held = self.k >= self.stride.n - 1 and self._sw["i"] >= self._sw["n_user"] - 1
        if held:
            self.stride, self.next_stride = self.next_stride, self.source.next_stride()
            self.k = 0
        pos = np.array(self.points[point], float)
        self._begin_stance(np.array(self.hip, float), self.thigh, self.knee, self.ankle, float(self.hip_vel[0]),
                           float(self.hip_vel[2]), pivot=point, pivot_pos=pos)
        # From this tick on the truth is the planted leg (the swing step left the sole a
        # fraction of a millimetre inside pybullet's soft contact).
        self._apply_stance_sample()

    # ------------------------------------------------------------ public
    def step(self, command=None) -> None:
        """Advance 1 ms.

        ``command`` is (knee, knee_vel, ankle, ankle_vel) in rad and rad/s, or a callable
        ``f(swing_time_s) -> command`` that the rig calls in swing at the swing time of this
        step (so a trajectory is sampled at the right time even on the toe-off step), or None
        (hold the current angles).  Every command passes the :class:`CommandLimiter`.
        """
        self.step_index += 1
        self.t = self.step_index / RIG_HZ
        if self.phase == "stance":
            st = self._st
            st["i"] += 1
            self._advance_user()
            if st["i"] == st["n_anchor"]:
                self.events.append(Event(self.t, "stance_anchor", self.swing_index, self.controller))
                # The A/B choice for the next swing is made here, in stance, unseen by the user model.
                self.next_controller = self._draw_controller()
            if st["i"] >= st["n"]:
                st["i"] = st["n"] - 1
                self._apply_stance_sample()
                self._begin_swing()
                self._swing_step(command)
            else:
                self._apply_stance_sample()
        else:
            self._swing_step(command)

    def drain(self) -> tuple[list[Event], list[Trip]]:
        """Events and trips since the last call."""
        ev, tr = self.events, self.trips
        self.events, self.trips = [], []
        return ev, tr

    # -- truth helpers for sensors
    @property
    def thigh_rotation(self) -> np.ndarray:
        c, s = math.cos(self.thigh), math.sin(self.thigh)
        # R_y(−θh)
        return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])

    def ray_cast(self, origin, direction, max_range: float) -> float:
        """pybullet ray from ``origin`` along unit ``direction``: hit distance (m) or inf."""
        end = [origin[0] + direction[0] * max_range, origin[1] + direction[1] * max_range,
               origin[2] + direction[2] * max_range]
        hit = pb.rayTest(list(origin), end, physicsClientId=self.cid)[0]
        if hit[0] < 0:
            return math.inf
        return hit[2] * max_range
