"""The simulated user: prosthesis-side thigh angle and hip height, stride by stride.

A *stride* runs from the user's prosthesis-side heel strike to the next one:
stance first, then swing.  Every source (the calibrated default user here, a
user-gait CSV in :mod:`services.acquisition.user_gait_csv`) hands the rig
:class:`Stride` objects sampled at the rig rate, so the rig's per-millisecond
work is an array lookup.

The default user (:class:`GaitModel`) is a Fourier series in a stance/swing
normalised phase, calibrated by :mod:`services.acquisition.calibrate_gait` into
``default_gait.json``.  Each stride draws, from a seeded Generator:

* its duration (cadence) and stance fraction;
* the thigh amplitude and offset and the hip-height excursion;
* the timing of swing events (a smooth warp of the swing phase);

with standard deviations from the calibration, scaled by ``gait.variability``.
Walking speed ``gait.speed_m_s`` scales cadence and amplitude from the
calibration speed: stride time ∝ (v0/v)^½ and excursions ∝ (v/v0)^½, so that
stride length ∝ (v/v0)^½ as well (a common simplification of the measured
speed–cadence relation), and the stance fraction shrinks slightly with speed.

Consecutive strides meet continuously: a stride's parameters blend from the
previous stride's over its stance (quintic smoothstep), so the swing — where
trips happen — has exactly the drawn parameters.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from services.common.knobs import Configurable, knob

DEFAULT_GAIT_PATH = Path(__file__).with_name("default_gait.json")
RIG_HZ = 1000.0


def smoothstep(u: np.ndarray | float) -> np.ndarray:
    """Quintic smoothstep: 0 → 1 on [0, 1] with zero slope and curvature at both ends."""
    u = np.clip(np.asarray(u, float), 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


@dataclass
class Stride:
    """One user stride from heel strike, sampled at ``RIG_HZ``. Angles in radians."""

    index: int
    thigh: np.ndarray        # global thigh angle, rad, flexion positive
    hip: np.ndarray          # hip joint height above ground, m (before the rig's fitting offset)
    n_stance: int            # samples in stance; swing is thigh[n_stance:]

    def __post_init__(self) -> None:
        self.thigh = np.ascontiguousarray(self.thigh, float)
        self.hip = np.ascontiguousarray(self.hip, float)
        self.thigh_vel = np.gradient(self.thigh) * RIG_HZ
        self.hip_vel = np.gradient(self.hip) * RIG_HZ

    @property
    def n(self) -> int:
        return len(self.thigh)

    @property
    def duration_s(self) -> float:
        return self.n / RIG_HZ

    @property
    def stance_s(self) -> float:
        return self.n_stance / RIG_HZ

    @property
    def swing_s(self) -> float:
        return (self.n - self.n_stance) / RIG_HZ


class StrideSource(Protocol):
    def next_stride(self) -> Stride: ...

    def describe(self) -> dict: ...


def fourier_eval(c, phase: np.ndarray) -> np.ndarray:
    c = np.asarray(c, float)
    out = np.full(np.shape(phase), c[0])
    for j in range(1, (len(c) - 1) // 2 + 1):
        w = 2 * np.pi * j * phase
        out = out + c[2 * j - 1] * np.cos(w) + c[2 * j] * np.sin(w)
    return out


@dataclass(frozen=True)
class GaitParams(Configurable):
    speed_m_s: float = knob("gait.speed_m_s")
    variability: float = knob("gait.variability")    # multiplies every calibrated standard deviation
    path: str = knob("gait.coefficients_file")       # coefficients file; empty = the committed default


class GaitModel:
    """The calibrated default user. Pure and deterministic for its Generator."""

    def __init__(self, params: GaitParams | None = None, rng: np.random.Generator | None = None,
                 coeffs: dict | None = None):
        self.p = params or GaitParams()
        if coeffs is None:
            coeffs = json.loads(Path(self.p.path or DEFAULT_GAIT_PATH).read_text())
        self.c = coeffs
        self.rng = rng if rng is not None else np.random.default_rng(0)
        v = self.c["variability"]
        k = self.p.variability
        self.sd = {name: k * float(val) for name, val in v.items()}
        ratio = self.p.speed_m_s / float(self.c["nominal_speed_m_s"])
        self.stride_s = float(self.c["stride_s"]) / math.sqrt(ratio)
        self.amp_scale = math.sqrt(ratio)
        self.stance_fraction = float(np.clip(self.c["stance_fraction"] - 0.05 * (ratio - 1.0), 0.5, 0.7))
        self.s0 = float(self.c["stance_fraction"])
        grid = np.linspace(0, 1, 1001)
        self.thigh_mean = float(np.mean(fourier_eval(self.c["thigh_angle_deg"], grid)))
        self.hip_mean = float(np.mean(fourier_eval(self.c["hip_height_m"], grid)))
        self._index = 0
        self._prev = None

    def describe(self) -> dict:
        return {"source": "default", "speed_m_s": self.p.speed_m_s, "stride_s": self.stride_s,
                "stance_fraction": self.stance_fraction, "variability": self.p.variability}

    def _draw(self) -> dict:
        r = self.rng
        return {
            "T": self.stride_s * (1.0 + self.sd["stride_s_cv"] * r.standard_normal()),
            "s": self.stance_fraction + self.sd["stance_fraction_sd"] * r.standard_normal(),
            "amp": self.amp_scale * (1.0 + self.sd["thigh_amplitude_cv"] * r.standard_normal()),
            "off": self.sd["thigh_offset_sd_deg"] * r.standard_normal(),
            "warp": float(np.clip(self.sd["swing_peak_timing_sd"] * r.standard_normal(), -0.25, 0.25)),
            "hip": self.amp_scale * (1.0 + self.sd["hip_excursion_cv"] * r.standard_normal()),
        }

    def next_stride(self) -> Stride:
        cur = self._draw()
        prev = self._prev or cur
        n = max(int(round(cur["T"] * RIG_HZ)), 200)
        n_st = int(round(np.clip(cur["s"], 0.4, 0.8) * n))
        i = np.arange(n)
        stance = i < n_st
        u_sw = (i - n_st) / max(n - n_st, 1)
        u_sw = u_sw + cur["warp"] * np.sin(np.pi * np.clip(u_sw, 0, 1)) / np.pi
        phase = np.where(stance, i / n_st * self.s0, self.s0 + u_sw * (1 - self.s0))
        # Parameters blend from the previous stride's across this stance.
        b = np.where(stance, smoothstep(i / n_st), 1.0)
        par = {k: prev[k] + (cur[k] - prev[k]) * b for k in ("amp", "off", "hip")}
        th = fourier_eval(self.c["thigh_angle_deg"], phase)
        hp = fourier_eval(self.c["hip_height_m"], phase)
        thigh_deg = self.thigh_mean + par["amp"] * (th - self.thigh_mean) + par["off"]
        hip = self.hip_mean + par["hip"] * (hp - self.hip_mean)
        self._prev = cur
        s = Stride(self._index, np.radians(thigh_deg), hip, n_st)
        self._index += 1
        return s
