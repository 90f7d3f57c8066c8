"""The leg's safety off the bench (pure): what the joints do when something is wrong.

Every tick :meth:`LegSafety.step` takes what the leg knows (its sensors' health, how old the
lab's newest estimate and message are, e-stop requests) and returns the mode the joints are
driven in.  The modes and their faults (``deploy/REAL_LEG.md``, "Safe states"):

========== ==================================================== =====================================
mode       entered on                                           the joints
========== ==================================================== =====================================
homing     start (``osl.homing_s``)                             safe impedance ramping to the stance pose
walking    homing done, and no fault                            stance impedance; in swing the plan, or
                                                                the minimum-jerk swing (no fresh plan:
                                                                the arbiter; no estimate newer than
                                                                ``osl.estimate_stale_ms``: here)
passive    nothing from the lab for ``osl.lab_timeout_ms``      safe impedance about the measured pose;
           (lost router)                                        walking again once the lab is heard for
                                                                ``osl.lab_recover_ms`` and in stance
hold       a non-finite joint encoder, a frozen one (unchanged  safe impedance about the actuators' own
           ``osl.frozen_ms`` while its motor moved), non-finite angle (their encoders), latched
           IMU samples for ``osl.imu_fault_ms``, motor current
           over ``osl.*_current_limit_a``
estop      ``osl.estop`` (dashboard, clinician role, audited)  safe impedance about the measured pose,
           or the leg's own computer (SIGUSR1)                  latched; ``osl.estop = false`` homes again
========== ==================================================== =====================================

Plans beyond the limits are not a mode: every command passes the command limiter (joint and
velocity limits, ``services/common/safety.py``) and then the torque clamp (the set-point is kept
within ``τ_max / k`` of the measured angle), and the clamps are counted.  A LIDAR dropout is not
a mode either: ``lidar_valid = false``, as the simulated sensor's.  Each mode change is a
:class:`Transition` with the rig time the fault was detected; the source sends the safe command
on that same tick and the recording (``safety/leg``) says so.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from services.common.knobs import Configurable, knob


@dataclass(frozen=True)
class SafetyParams(Configurable):
    estimate_stale_ms: float = knob("osl.estimate_stale_ms")
    lab_timeout_ms: float = knob("osl.lab_timeout_ms")
    lab_recover_ms: float = knob("osl.lab_recover_ms")
    frozen_ms: float = knob("osl.frozen_ms")
    frozen_motion_deg: float = knob("osl.frozen_motion_deg")
    imu_fault_ms: float = knob("osl.imu_fault_ms")
    homing_s: float = knob("osl.homing_s")
    knee_current_limit_a: float = knob("osl.knee_current_limit_a")
    ankle_current_limit_a: float = knob("osl.ankle_current_limit_a")


@dataclass
class Transition:
    t: float             # rig time of the tick that changed the mode (the safe command goes out on it)
    mode: str
    fault: str           # "" when none
    detail: str
    detected_t: float    # rig time the fault's rule fired


@dataclass
class Health:
    """One tick's sensor health, from the source."""
    encoders_finite: bool = True
    imu_finite: bool = True
    knee_enc_deg: float = 0.0
    ankle_enc_deg: float = 0.0
    knee_motor_deg: float = 0.0
    ankle_motor_deg: float = 0.0
    knee_current_a: float = 0.0
    ankle_current_a: float = 0.0


class FrozenEncoder:
    """An encoder is frozen when its reading has not changed over a window in which the motor's own
    encoder moved more than ``motion_deg`` (the two encoders cross-check each other)."""

    def __init__(self, window_ms: float, motion_deg: float):
        self.n = max(int(round(window_ms)), 2)
        self.motion = motion_deg
        self.enc: list[float] = []
        self.mot: list[float] = []

    def __call__(self, enc_deg: float, motor_deg: float) -> bool:
        self.enc.append(enc_deg)
        self.mot.append(motor_deg)
        if len(self.enc) > self.n:
            del self.enc[0], self.mot[0]
        if len(self.enc) < self.n:
            return False
        return max(self.enc) == min(self.enc) and max(self.mot) - min(self.mot) > self.motion


class LegSafety:
    def __init__(self, p: SafetyParams):
        self.p = p
        self.mode = "homing"
        self.fault = ""
        self.t0: float | None = None
        self.frozen = {"knee": FrozenEncoder(p.frozen_ms, p.frozen_motion_deg),
                       "ankle": FrozenEncoder(p.frozen_ms, p.frozen_motion_deg)}
        self.imu_bad_since: float | None = None
        self.lab_heard_since: float | None = None
        self.estop_source = ""
        self.counts = {"transitions": 0, "estops": 0, "holds": 0, "passive": 0, "no_estimate": 0}
        self.no_estimate = False

    def request_estop(self, source: str) -> None:
        """From the dashboard (``osl.estop``) or the leg's own computer; applied on the next tick."""
        self.estop_source = source or "estop"

    def reset(self) -> None:
        """``osl.estop = false``: clear the e-stop and a latched hold, and home again (their causes are
        re-checked every tick: a fault still present holds again at once)."""
        self.estop_source = ""
        if self.mode in ("estop", "hold"):
            self.mode, self.fault = "homing", "reset"
            self.t0 = None

    def step(self, t: float, phase: str, h: Health, lab_age_s: float, estimate_age_s: float) -> list[Transition]:
        p = self.p
        out: list[Transition] = []
        if self.t0 is None:
            self.t0 = t

        def go(mode: str, fault: str, detail: str, detected: float | None = None) -> None:
            if (mode, fault) == (self.mode, self.fault):
                return
            self.mode, self.fault = mode, fault
            self.counts["transitions"] += 1
            out.append(Transition(t, mode, fault, detail, t if detected is None else detected))

        # faults that hold the joints: checked first, whatever the mode
        fault = ""
        if self.estop_source:
            if self.mode != "estop":
                self.counts["estops"] += 1
            go("estop", self.estop_source, "emergency stop: both joints to the safe impedance")
            return out
        if self.mode == "estop":
            return out
        if not h.encoders_finite:
            fault, detail = "nan_sensor", "a joint encoder read a non-finite angle"
        else:
            for j, enc, mot in (("knee", h.knee_enc_deg, h.knee_motor_deg), ("ankle", h.ankle_enc_deg, h.ankle_motor_deg)):
                if self.frozen[j](enc, mot):
                    fault, detail = "frozen_encoder", f"the {j} encoder has not changed for {p.frozen_ms:g} ms while its motor moved"
                    break
        if h.imu_finite:
            self.imu_bad_since = None
        elif self.imu_bad_since is None:
            self.imu_bad_since = t
        if not fault and self.imu_bad_since is not None and (t - self.imu_bad_since) * 1e3 + 1e-9 >= p.imu_fault_ms:
            fault, detail = "nan_sensor", f"the IMU read non-finite values for {p.imu_fault_ms:g} ms"
        for j, cur, lim in (("knee", h.knee_current_a, p.knee_current_limit_a), ("ankle", h.ankle_current_a, p.ankle_current_limit_a)):
            if not fault and not (abs(cur) <= lim):
                fault, detail = "over_current", f"{j} motor current {cur:.1f} A beyond {lim:g} A"
        if fault:
            if self.mode != "hold":
                self.counts["holds"] += 1
            go("hold", fault, detail)
            return out
        if self.mode == "hold":
            return out                                       # latched until reset
        # the lab
        lost = lab_age_s * 1e3 > p.lab_timeout_ms
        if lost:
            self.lab_heard_since = None
            if self.mode != "passive" or self.fault != "lost_lab":
                if self.mode != "passive":
                    self.counts["passive"] += 1
                go("passive", "lost_lab", f"nothing from the lab for {lab_age_s * 1e3:.0f} ms: passive impedance hold",
                   detected=t - lab_age_s + p.lab_timeout_ms / 1e3)
            return out
        if self.lab_heard_since is None:
            self.lab_heard_since = t
        if self.mode == "homing":
            if t - self.t0 >= p.homing_s - 1e-9:
                go("walking", "", "homed")
            return out
        if self.mode == "passive":
            if phase == "stance" and (t - self.lab_heard_since) * 1e3 >= p.lab_recover_ms:
                go("walking", "", "the lab is back")
            return out
        # walking: a swing with no estimate runs the minimum-jerk swing
        stale = estimate_age_s * 1e3 > p.estimate_stale_ms
        if stale and not self.no_estimate and phase == "swing":
            self.counts["no_estimate"] += 1
        self.no_estimate = stale
        return out


def homing_blend(t_since_start: float, homing_s: float) -> float:
    """0 → 1 over the homing time (smooth at both ends)."""
    u = min(max(t_since_start / homing_s, 0.0), 1.0)
    return u * u * (3 - 2 * u)


def torque_clamp(setpoint: float, measured: float, k: float, tau_max: float) -> tuple[float, bool]:
    """Keep an impedance set-point within τ_max / k of the measured angle (rad): |k (θ* − θ)| ≤ τ_max."""
    if k <= 0 or not math.isfinite(measured):
        return setpoint, False
    d = tau_max / k
    c = min(max(setpoint, measured - d), measured + d)
    return c, c != setpoint
