"""A user gait from a CSV file (ARCHITECTURE.md, "User-gait CSV"), looped stride by stride.

Header ``time_s,thigh_angle_deg,hip_height_m[,stance]``; at least 50 Hz.  Bad
rows are refused with a :class:`UserError` naming the file and the row (data
row N is line N + 1 of the file).

Strides are cut at the user's heel strikes: rises of ``stance`` from 0 to 1
when the column is there; otherwise at the peaks of thigh flexion (late swing,
just before heel strike), with toe-off taken at the following thigh-extension
minimum, which is close to toe-off in normal walking.  Each stride is
resampled to the rig's 1 kHz with a cubic spline (a linear resampling would
put steps into the derivatives the IMU model needs), and the strides play in
file order, then again from the first; the joint between the last and the
first stride is smoothed over 100 ms.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from services.acquisition.gait_model import RIG_HZ, Stride, smoothstep
from services.common.errors import UserError

REQUIRED = ("time_s", "thigh_angle_deg", "hip_height_m")
MIN_RATE_HZ = 50.0
HIP_RANGE_M = (0.5, 1.3)
THIGH_MAX_DEG = 80.0
JOIN_SAMPLES = 100


def load_user_gait_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read and validate; returns columns as arrays (stance as bool if present)."""
    path = Path(path)
    try:
        f = path.open(newline="")
    except OSError as e:
        raise UserError(f"{path}: cannot read user-gait CSV ({e.strerror})") from None
    with f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise UserError(f"{path}: empty file; expected header {','.join(REQUIRED)}[,stance]") from None
        except (csv.Error, UnicodeDecodeError) as e:
            raise UserError(f"{path}: not a CSV file ({e})") from None
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise UserError(f"{path}: header lacks column {missing[0]!r}; expected "
                            f"{','.join(REQUIRED)}[,stance]")
        cols = {c: header.index(c) for c in REQUIRED}
        has_stance = "stance" in header
        if has_stance:
            cols["stance"] = header.index("stance")
        need = max(cols.values()) + 1
        rows: list[list[float]] = []
        last_t = -math.inf
        try:
            for rowno, row in enumerate(reader, start=1):
                where = f"{path}: row {rowno} (line {rowno + 1})"
                if not row or all(not x.strip() for x in row):
                    continue
                if len(row) < need:
                    raise UserError(f"{where}: missing column(s); expected {len(header)} values, got {len(row)}")
                vals = {}
                for c, i in cols.items():
                    text = row[i].strip()
                    try:
                        v = float(text)
                    except ValueError:
                        raise UserError(f"{where}: {c} = {text!r} is not a number") from None
                    if not math.isfinite(v):
                        raise UserError(f"{where}: {c} is {text!r}; values must be finite")
                    vals[c] = v
                t = vals["time_s"]
                if t <= last_t:
                    raise UserError(f"{where}: time_s {t:g} does not increase (previous {last_t:g})")
                if rows and t - last_t > 1.0 / MIN_RATE_HZ + 1e-9:
                    raise UserError(f"{where}: gap of {t - last_t:g} s; the sampling rate must be at least "
                                    f"{MIN_RATE_HZ:g} Hz")
                h = vals["hip_height_m"]
                if not HIP_RANGE_M[0] <= h <= HIP_RANGE_M[1]:
                    raise UserError(f"{where}: hip_height_m {h:g} outside {HIP_RANGE_M[0]}–{HIP_RANGE_M[1]} m")
                if abs(vals["thigh_angle_deg"]) > THIGH_MAX_DEG:
                    raise UserError(f"{where}: |thigh_angle_deg| {abs(vals['thigh_angle_deg']):g} over "
                                    f"{THIGH_MAX_DEG:g}°")
                if has_stance and vals["stance"] not in (0.0, 1.0):
                    raise UserError(f"{where}: stance must be 0 or 1, got {row[cols['stance']].strip()!r}")
                last_t = t
                rows.append([vals[c] for c in cols])
        except csv.Error as e:
            raise UserError(f"{path}: row {reader.line_num - 1}: malformed CSV ({e})") from None
    if len(rows) < 2:
        raise UserError(f"{path}: needs at least two data rows")
    a = np.array(rows)
    out = {c: a[:, j] for j, c in enumerate(cols)}
    if has_stance:
        out["stance"] = out["stance"] > 0.5
    return out


def _cuts(data: dict[str, np.ndarray], path) -> list[tuple[int, int, int]]:
    """(start, toe_off, end) sample indices of each complete stride."""
    th = data["thigh_angle_deg"]
    t = data["time_s"]
    if "stance" in data:
        st = data["stance"].astype(int)
        hs = np.where(np.diff(st) == 1)[0] + 1
        out = []
        for a, b in zip(hs[:-1], hs[1:]):
            seg = st[a:b]
            if seg.all() or not seg.any():
                continue
            out.append((a, a + int(np.argmin(seg)), b))
    else:
        dt = float(np.median(np.diff(t)))
        gap = max(int(0.6 / dt), 1)
        peaks = []
        for i in range(1, len(th) - 1):
            if th[i] >= th[i - 1] and th[i] > th[i + 1] and (not peaks or i - peaks[-1] >= gap):
                lo, hi = max(0, i - gap // 2), min(len(th), i + gap // 2)
                if th[i] == th[lo:hi].max():
                    peaks.append(i)
        out = [(a, a + int(np.argmin(th[a:b])), b) for a, b in zip(peaks[:-1], peaks[1:])]
    if not out:
        raise UserError(f"{path}: no complete stride found (need two heel strikes"
                        + (" in the stance column)" if "stance" in data else "; add a stance column)"))
    return out


class CsvGait:
    """A :class:`~services.acquisition.gait_model.StrideSource` playing a user-gait file."""

    def __init__(self, path: str | Path):
        from scipy.interpolate import CubicSpline

        self.path = Path(path)
        data = load_user_gait_csv(self.path)
        t = data["time_s"]
        self._strides = []
        for a, to, b in _cuts(data, self.path):
            tt = t[a:b + 1] - t[a]
            n = int(round(tt[-1] * RIG_HZ))
            grid = np.arange(n) / RIG_HZ
            th = CubicSpline(tt, np.radians(data["thigh_angle_deg"][a:b + 1]))(grid)
            hp = CubicSpline(tt, data["hip_height_m"][a:b + 1])(grid)
            n_st = int(round((t[to] - t[a]) * RIG_HZ))
            self._strides.append((th, hp, n_st))
        self._k = 0
        self._last: tuple[float, float] | None = None
        self.thigh_offset_rad = 0.0      # gait.thigh_offset_deg (the recording's IMU offset), set by the rig

    def describe(self) -> dict:
        return {"source": "csv", "path": str(self.path), "strides_in_file": len(self._strides)}

    def next_stride(self) -> Stride:
        th, hp, n_st = self._strides[self._k % len(self._strides)]
        th, hp = th + self.thigh_offset_rad, hp.copy()
        if self._last is not None:
            # Where the loop wraps (or a stride was skipped) the ends do not meet: blend them.
            w = 1.0 - smoothstep(np.arange(min(JOIN_SAMPLES, len(th))) / JOIN_SAMPLES)
            th[:len(w)] += (self._last[0] - th[0]) * w
            hp[:len(w)] += (self._last[1] - hp[0]) * w
        s = Stride(self._k, th, hp, n_st)
        self._last = (float(th[-1]) + float(s.thigh_vel[-1]) / RIG_HZ, float(hp[-1]) + float(s.hip_vel[-1]) / RIG_HZ)
        self._k += 1
        return s
