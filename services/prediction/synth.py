"""Synthetic swing trajectories for tests and benchmarks (no recordings needed).

Plausible shapes, not a gait model: the thigh flexes from about −10° at toe-off
to about +24° at 80 % of swing; the hip height follows the contralateral
stance vault (a few cm).  Each swing gets its own duration, amplitudes and a
few smooth Gaussian bumps, so the residuals about the mean are correlated in
time like real ones.  ``trip=True`` lays a trip-elicitation hip lowering over
the swing (3–8 cm, starting 50–200 ms in), which is what conditioning must
track.  Deterministic for a seed.
"""
from __future__ import annotations

import numpy as np

Swing = tuple[np.ndarray, np.ndarray, np.ndarray]  # (swing time s, thigh rad, hip height m)


def _minjerk(x):
    x = np.clip(x, 0.0, 1.0)
    return x ** 3 * (10 - 15 * x + 6 * x * x)


def _bumps(rng, t, n, amp, width=(0.05, 0.15)):
    out = np.zeros_like(t)
    for _ in range(n):
        c = rng.uniform(-0.05, 0.55)
        w = rng.uniform(*width)
        out += amp * rng.standard_normal() * np.exp(-0.5 * ((t - c) / w) ** 2)
    return out


def synthetic_swings(n: int, seed: int, *, trip: bool = False, rate_hz: float = 1000.0,
                     noise: tuple[float, float] = (0.003, 0.0015)) -> list[Swing]:
    """``n`` swings sampled at ``rate_hz`` in swing time; white measurement noise (rad, m)."""
    rng = np.random.default_rng(seed)
    out: list[Swing] = []
    for _ in range(n):
        dur = float(np.clip(0.45 + 0.03 * rng.standard_normal(), 0.35, 0.6))
        t = (rng.uniform() + np.arange(int(dur * rate_hz))) / rate_hz
        u = t / dur
        th0 = -0.17 + 0.03 * rng.standard_normal()
        thp = 0.42 + 0.04 * rng.standard_normal()
        up = 0.8
        thigh = th0 + (thp - th0) * _minjerk(u / up) - 0.04 * np.clip((u - up) / (1 - up), 0, None) ** 2
        thigh += _bumps(rng, t, 3, 0.02)
        h0 = 0.875 + 0.01 * rng.standard_normal()
        A = 0.02 + 0.005 * rng.standard_normal()
        height = h0 + A * np.sin(np.pi * (0.9 * u + 0.05)) + _bumps(rng, t, 3, 0.004)
        if trip:
            d = rng.uniform(0.03, 0.08)
            w = rng.uniform(0.05, 0.1)
            tc = rng.uniform(0.05, 0.2) + 1.5 * w
            dip = np.exp(-0.5 * ((t - tc) / w) ** 2)
            height -= d * dip
            thigh += 0.6 * d * dip     # lowering the hip comes with some extra thigh flexion
        thigh += noise[0] * rng.standard_normal(t.size)
        height += noise[1] * rng.standard_normal(t.size)
        out.append((t, thigh, height))
    return out
