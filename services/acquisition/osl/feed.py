"""A recorded session's sensor values as the leg's devices would have read them (offline lab).

:func:`write_feed` takes a recording's sensor frames and writes, through the OSL source's own unit
conversion inverted (:func:`~services.acquisition.osl.units.readings_from_frame`), one row of SDK
readings per tick to an ``.npz``; :class:`Feed` reads it back in the leg's environment (numpy only)
for ``osl.offline_feed``, where the SDK's offline devices are fed it.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.acquisition.osl.units import LegUnits, Readings, readings_from_frame
from services.common.errors import UserError

COLUMNS = ("knee_enc_rad", "ankle_enc_rad", "knee_motor_rad", "ankle_motor_rad", "knee_current_ma",
           "ankle_current_ma", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z", "fx", "fy", "fz",
           "range_raw_m")


def rows_from_frames(frames, units: LegUnits) -> np.ndarray:
    out = np.empty((len(frames), len(COLUMNS)))
    for i, f in enumerate(frames):
        r = readings_from_frame(f, units)
        out[i] = (r.knee_enc_rad, r.ankle_enc_rad, r.knee_motor_rad, r.ankle_motor_rad, r.knee_current_ma,
                  r.ankle_current_ma, *r.acc, *r.gyro, *r.force,
                  math.nan if r.range_raw_m is None else r.range_raw_m)
    return out


def write_feed(recording: str | Path, out: str | Path, cfg, seconds: float | None = None) -> int:
    """The recording's frames (``sensors/frame``, from its batches) as device readings; returns the row count."""
    from services.common import mcap_io

    frames = [m for _, name, m, _ in mcap_io.read_messages([str(recording)], topics=["sensors/frame"])
              if name == "sensors/frame"]
    if seconds is not None and frames:
        frames = [f for f in frames if f.t - frames[0].t <= seconds]
    if not frames:
        raise UserError(f"{recording}: no sensor frames to feed")
    rows = rows_from_frames(frames, LegUnits.from_config(cfg))
    np.savez_compressed(out, rows=rows, columns=np.array(COLUMNS), t=np.array([f.t for f in frames]))
    return len(rows)


class Feed:
    def __init__(self, path: str | Path):
        p = Path(path)
        if not p.exists():
            raise UserError(f"osl.offline_feed: {str(path)!r} does not exist")
        try:
            with np.load(p) as z:
                cols = [str(c) for c in z["columns"]]
                rows = np.asarray(z["rows"], float)
        except (OSError, ValueError, KeyError) as e:
            raise UserError(f"osl.offline_feed: {str(path)!r} is not a feed ({e})") from None
        if cols != list(COLUMNS):
            raise UserError(f"osl.offline_feed: {str(path)!r} has columns {cols}, expected {list(COLUMNS)}")
        self.rows = rows
        self.i = 0

    def __len__(self) -> int:
        return len(self.rows)

    def next(self) -> Readings | None:
        if self.i >= len(self.rows):
            return None
        r = self.rows[self.i].tolist()
        self.i += 1
        rng = r[15]
        return Readings(knee_enc_rad=r[0], ankle_enc_rad=r[1], knee_motor_rad=r[2], ankle_motor_rad=r[3],
                        knee_current_ma=r[4], ankle_current_ma=r[5], acc=(r[6], r[7], r[8]), gyro=(r[9], r[10], r[11]),
                        force=(r[12], r[13], r[14]), range_raw_m=None if math.isnan(rng) else rng)
