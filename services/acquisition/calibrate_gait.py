"""Calibrate the default user gait model from the reference walking data.

    python -m services.acquisition.calibrate_gait DATA_DIR [--out services/acquisition/default_gait.json]

DATA_DIR is the folder holding ``nonan_healthy_young.csv``,
``user_gait_example.csv`` and ``opensim_subject01_walk_ik.mot`` (see that
folder's README).  The data itself is never copied: only the derived numbers
(Fourier coefficients, stance fraction, stride variability) are written, with
their provenance.

What is derived, and from where:

* the thigh angle over the gait cycle: the right thigh pitch of the NONAN
  recording, strides cut at its heel strikes (contact 0 → 1000), resampled on
  a stance/swing-normalised phase and averaged.  The IMU mounting offset of
  that recording is removed by matching the cycle mean to the OpenSim
  subject's global thigh angle (pelvis_tilt + hip_flexion_r), the one
  recording with anatomical offsets;
* the hip height: the ``hip_height_m`` column of ``user_gait_example.csv``
  (the stance-leg projection of the same NONAN recording, see the README),
  averaged the same way; the OpenSim pelvis excursion is recorded beside it
  as a cross-check of the amplitude;
* stride-to-stride variability: per-stride duration, stance fraction, thigh
  amplitude, thigh offset, timing of peak swing flexion and hip excursion.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

N_HARMONICS = 8
N_PHASE = 200
# Self-selected walking speed assumed for the calibration subject: the NONAN
# data has no speed; 1.25 m/s is typical for healthy young adults overground.
NOMINAL_SPEED_M_S = 1.25


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    d = np.genfromtxt(path, delimiter=",", names=True)
    return {n: np.asarray(d[n], float) for n in d.dtype.names}


def _read_mot(path: Path) -> dict[str, np.ndarray]:
    text = path.read_text().split("endheader", 1)[1].strip().splitlines()
    names = [n.strip() for n in text[0].split("\t")]
    a = np.array([[float(x) for x in r.split()] for r in text[1:]])
    return {n: a[:, i] for i, n in enumerate(names)}


def phase_of_stride(n: int, n_stance: int) -> np.ndarray:
    """Canonical phase of each sample: stance maps to [0, s0), swing to [s0, 1) (s0 fixed later)."""
    i = np.arange(n)
    return np.where(i < n_stance, i / n_stance, 1.0 + (i - n_stance) / max(n - n_stance, 1))


def fourier_fit(phase: np.ndarray, y: np.ndarray, k: int = N_HARMONICS) -> list[float]:
    """Least-squares [a0, a1, b1, a2, b2, ...] of y(phase) = a0 + Σ a_j cos 2πjφ + b_j sin 2πjφ."""
    cols = [np.ones_like(phase)]
    for j in range(1, k + 1):
        cols += [np.cos(2 * np.pi * j * phase), np.sin(2 * np.pi * j * phase)]
    A = np.stack(cols, axis=1)
    c, *_ = np.linalg.lstsq(A, y, rcond=None)
    return [float(x) for x in c]


def calibrate(data_dir: Path) -> dict:
    nonan_p = data_dir / "nonan_healthy_young.csv"
    example_p = data_dir / "user_gait_example.csv"
    mot_p = data_dir / "opensim_subject01_walk_ik.mot"
    for p in (nonan_p, example_p, mot_p):
        if not p.exists():
            raise SystemExit(f"calibrate_gait: {p} not found")
    d = _read_csv(nonan_p)
    ex = _read_csv(example_p)
    mot = _read_mot(mot_p)
    dt = float(np.median(np.diff(d["time"])))
    contact = d["contact_rt"] > 0
    hs = np.where(np.diff(contact.astype(int)) == 1)[0] + 1
    thigh = d["thigh_pitch_rt_deg"]
    hip = ex["hip_height_m"]
    if len(hip) != len(thigh):
        raise SystemExit("calibrate_gait: user_gait_example.csv and the NONAN file differ in length")

    os_thigh = mot["pelvis_tilt"] + mot["hip_flexion_r"]
    offset_deg = float(np.mean(os_thigh) - np.mean(thigh[hs[0]:hs[-1]]))

    strides = []
    for a, b in zip(hs[:-1], hs[1:]):
        c = contact[a:b]
        n_st = int(np.argmin(c)) if not c.all() else len(c)
        if n_st < 10 or n_st >= len(c) - 10:
            continue
        strides.append((a, b, n_st))
    durations = np.array([(b - a) * dt for a, b, _ in strides])
    stance_frac = np.array([n_st / (b - a) for a, b, n_st in strides])
    s0 = float(np.mean(stance_frac))

    grid = (np.arange(N_PHASE) + 0.5) / N_PHASE
    th_rs, hip_rs, amp, off, peak_t, hip_exc = [], [], [], [], [], []
    for a, b, n_st in strides:
        n = b - a
        ph = phase_of_stride(n, n_st)
        # Canonical phase with toe-off at s0.
        canon = np.where(ph < 1, ph * s0, s0 + (ph - 1) * (1 - s0))
        y = thigh[a:b] + offset_deg
        h = hip[a:b]
        th_rs.append(np.interp(grid, canon, y))
        hip_rs.append(np.interp(grid, canon, h))
        amp.append(y.max() - y.min())
        off.append(0.5 * (y.max() + y.min()))
        sw = y[n_st:]
        peak_t.append(np.argmax(sw) / max(len(sw), 1))
        hip_exc.append(np.percentile(h, 95) - np.percentile(h, 5))
    th_mean = np.mean(th_rs, axis=0)
    hip_mean = np.mean(hip_rs, axis=0)
    th_c = fourier_fit(grid, th_mean)
    hip_c = fourier_fit(grid, hip_mean)
    amp, off, peak_t, hip_exc = map(np.asarray, (amp, off, peak_t, hip_exc))

    return {
        "model": "fourier-gait-v1",
        "phase": "0 = prosthesis-side heel strike; stance on [0, stance_fraction), swing after; "
                 "value(φ) = a0 + Σ_j a_j cos(2πjφ) + b_j sin(2πjφ), coefficients [a0, a1, b1, a2, b2, ...]",
        "thigh_angle_deg": th_c,
        "hip_height_m": hip_c,
        "stance_fraction": s0,
        "stride_s": float(np.mean(durations)),
        "nominal_speed_m_s": NOMINAL_SPEED_M_S,
        "variability": {
            "stride_s_cv": float(np.std(durations) / np.mean(durations)),
            "stance_fraction_sd": float(np.std(stance_frac)),
            "thigh_amplitude_cv": float(np.std(amp) / np.mean(amp)),
            "thigh_offset_sd_deg": float(np.std(off)),
            "swing_peak_timing_sd": float(np.std(peak_t)),
            "hip_excursion_cv": float(np.std(hip_exc) / np.mean(hip_exc)),
        },
        "checks": {
            "strides": len(strides),
            "fit_rms_thigh_deg": float(np.sqrt(np.mean((_eval(th_c, grid) - th_mean) ** 2))),
            "fit_rms_hip_m": float(np.sqrt(np.mean((_eval(hip_c, grid) - hip_mean) ** 2))),
            "hip_excursion_p5_p95_m": float(np.mean(hip_exc)),
            "opensim_pelvis_ty_excursion_m": float(np.ptp(mot["pelvis_ty"])),
            "thigh_offset_removed_deg": offset_deg,
        },
        "provenance": {
            "thigh": f"{nonan_p.name} (sha256 {_sha(nonan_p)}), column thigh_pitch_rt_deg, strides from contact_rt; "
                     f"offset matched to the cycle mean of pelvis_tilt + hip_flexion_r in {mot_p.name} "
                     f"(sha256 {_sha(mot_p)})",
            "hip_height": f"{example_p.name} (sha256 {_sha(example_p)}), column hip_height_m",
            "script": "services/acquisition/calibrate_gait.py",
            "licence_note": "derived numbers only; the source data are not redistributed",
        },
    }


def _eval(c: list[float], phase: np.ndarray) -> np.ndarray:
    c = np.asarray(c)
    out = np.full_like(phase, c[0], dtype=float)
    for j in range(1, (len(c) - 1) // 2 + 1):
        out += c[2 * j - 1] * np.cos(2 * np.pi * j * phase) + c[2 * j] * np.sin(2 * np.pi * j * phase)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("default_gait.json"))
    args = ap.parse_args(argv)
    result = calibrate(args.data_dir)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}: {result['checks']['strides']} strides, stance fraction "
          f"{result['stance_fraction']:.3f}, stride {result['stride_s']:.3f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
