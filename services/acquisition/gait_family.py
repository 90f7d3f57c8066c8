"""A family of user gaits to test the rig, the EKF and the planner against (issue 14).

Every member is a user-gait CSV table (ARCHITECTURE.md: ``time_s, thigh_angle_deg, hip_height_m,
stance``) built from what this machine has:

* the calibrated default user (:class:`~services.acquisition.gait_model.GaitModel`), sampled;
* the NONAN young adult of ``../shared/data/gait/nonan_healthy_young.csv``, derived exactly as
  ``user_gait_example.csv`` was (``../shared/data/README.md``), for the right *or the left* leg
  (:func:`derive_nonan`);

each then re-timed (cadence), offset and scaled (thigh offset and range, hip-height excursion) and
made asymmetric (a shorter prosthesis-side stance, the hip lower in that side's swing) by
:func:`transform`.  :func:`family` lists the members the bench runs (``bench/bench_users.py``).

The shared data never go into the project: ``python -m services.acquisition.gait_family --tests``
writes *test-sized* derived gaits (a few strides, numbers only) for the family's extremes into
``tests/acquisition/data/`` when ``../shared/data`` is present; otherwise the family is made from
the default user alone.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "gait"
NONAN = SHARED / "nonan_healthy_young.csv"
TEST_DATA = Path(__file__).resolve().parents[2] / "tests" / "acquisition" / "data"
OUT_HZ = 200.0

# The README's stance-leg projection (metres).
_THIGH_L, _SHANK_L, _ANKLE_H, _HEEL_R, _TOE_R = 0.43, 0.43, 0.08, 0.06, 0.17


def _lowpass(x: np.ndarray, fs: float, fc: float = 8.0) -> np.ndarray:
    from scipy.signal import butter, filtfilt

    b, a = butter(2, fc / (fs / 2.0))
    return filtfilt(b, a, x)


def derive_nonan(path: str | Path = NONAN, leg: str = "rt", thigh_offset_deg: float = 0.0,
                 shank_offset_deg: float = 0.0) -> dict[str, np.ndarray]:
    """The user-gait columns of one leg of the NONAN file, derived as ``user_gait_example.csv`` was.

    ``thigh_angle_deg`` is that leg's thigh pitch, ``stance`` its contact; ``hip_height_m`` is the stance
    leg's vertical projection 0.43 cos(thigh) + 0.43 cos(shank) + the ankle height over the foot's rocker
    (about the heel with the toe up, about the toe with the heel up; δ = foot pitch − its stance median),
    averaged over the two legs in double support, low-passed at 8 Hz (zero phase).

    ``thigh_offset_deg`` / ``shank_offset_deg`` are added to both legs' segment pitches *before* the
    derivation, as an IMU mounted differently would: the hip height then carries the offsets' effect
    too (a real recording's offsets enter the derived hip height the same way).
    """
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head = rows[0]
    a = np.array(rows[1:], float)
    col = {h: a[:, i] for i, h in enumerate(head)}
    t = col["time"]
    fs = 1.0 / float(np.median(np.diff(t)))
    h, st = {}, {}
    for s in ("lt", "rt"):
        stance = col[f"contact_{s}"] > 0
        fp = col[f"foot_pitch_{s}_deg"]
        d = np.radians(fp - np.median(fp[stance]))
        ankle = np.where(d >= 0, _HEEL_R * np.sin(d) + _ANKLE_H * np.cos(d),
                         _TOE_R * np.sin(np.abs(d)) + _ANKLE_H * np.cos(d))
        h[s] = (_THIGH_L * np.cos(np.radians(col[f"thigh_pitch_{s}_deg"] + thigh_offset_deg))
                + _SHANK_L * np.cos(np.radians(col[f"shank_pitch_{s}_deg"] + shank_offset_deg)) + ankle)
        st[s] = stance
    both, lt_only = st["lt"] & st["rt"], st["lt"] & ~st["rt"]
    hip = np.where(both, 0.5 * (h["lt"] + h["rt"]), np.where(lt_only, h["lt"], h["rt"]))
    neither = ~st["lt"] & ~st["rt"]
    hip[neither] = 0.5 * (h["lt"] + h["rt"])[neither]
    return {"time_s": t - t[0], "thigh_angle_deg": col[f"thigh_pitch_{leg}_deg"] + thigh_offset_deg,
            "hip_height_m": _lowpass(hip, fs), "stance": st[leg].copy()}


def from_model(strides: int = 40, seed: int = 0, speed_m_s: float = 1.25) -> dict[str, np.ndarray]:
    """The calibrated default user, ``strides`` strides sampled at 200 Hz."""
    from services.acquisition.gait_model import RIG_HZ, GaitModel, GaitParams

    gm = GaitModel(GaitParams(speed_m_s=speed_m_s), rng=np.random.default_rng([seed, 1]))
    th, hp, st = [], [], []
    for _ in range(strides):
        s = gm.next_stride()
        th.append(np.degrees(s.thigh))
        hp.append(s.hip)
        st.append(np.arange(s.n) < s.n_stance)
    th, hp, st = np.concatenate(th), np.concatenate(hp), np.concatenate(st)
    step = int(round(RIG_HZ / OUT_HZ))
    t = np.arange(len(th)) / RIG_HZ
    return {"time_s": t[::step], "thigh_angle_deg": th[::step], "hip_height_m": hp[::step], "stance": st[::step]}


@dataclass(frozen=True)
class Variant:
    """How a base gait is changed.  Neutral values leave it as it is."""

    cadence: float = 1.0            # × strides per second (time divided by it)
    thigh_offset_deg: float = 0.0   # added to the thigh angle
    thigh_scale: float = 1.0        # thigh excursion about its mean
    hip_scale: float = 1.0          # hip-height excursion about its median
    stance_frac: float | None = None  # prosthesis-side stance fraction (asymmetry); None = as recorded
    swing_hip_drop_m: float = 0.0   # the hip lower by this at mid-swing of the prosthesis side (asymmetry)

    def label(self) -> str:
        parts = []
        if self.cadence != 1.0:
            parts.append(f"cadence×{self.cadence:g}")
        if self.thigh_offset_deg:
            parts.append(f"thigh{self.thigh_offset_deg:+g}°")
        if self.thigh_scale != 1.0:
            parts.append(f"thigh range×{self.thigh_scale:g}")
        if self.hip_scale != 1.0:
            parts.append(f"hip×{self.hip_scale:g}")
        if self.stance_frac is not None:
            parts.append(f"stance {self.stance_frac:g}")
        if self.swing_hip_drop_m:
            parts.append(f"swing hip −{100 * self.swing_hip_drop_m:g} cm")
        return ", ".join(parts) or "as recorded"


def _strides(stance: np.ndarray) -> list[tuple[int, int, int]]:
    hs = np.where(np.diff(stance.astype(int)) == 1)[0] + 1
    out = []
    for a, b in zip(hs[:-1], hs[1:]):
        seg = stance[a:b]
        if seg.any() and not seg.all():
            out.append((a, a + int(np.argmin(seg)), b))
    return out


def transform(data: dict[str, np.ndarray], v: Variant) -> dict[str, np.ndarray]:
    """``data`` changed as ``v`` says; whole strides only (heel strike to heel strike), 200 Hz."""
    t, th, hp, st = (np.asarray(data[k], float) for k in ("time_s", "thigh_angle_deg", "hip_height_m", "stance"))
    st = st > 0.5
    cuts = _strides(st)
    if not cuts:
        raise ValueError("no complete stride in the gait")
    ts, ths, hps, sts = [], [], [], []
    t0 = 0.0
    th_mean = float(np.mean(th[cuts[0][0]:cuts[-1][2]]))
    hp_med = float(np.median(hp[cuts[0][0]:cuts[-1][2]]))
    for a, to, b in cuts:
        T, Tst = t[b] - t[a], t[to] - t[a]
        sf = Tst / T if v.stance_frac is None else v.stance_frac
        Tn = T / v.cadence
        n = max(int(round(Tn * OUT_HZ)), 10)
        g = np.arange(n) / OUT_HZ                           # new stride time
        u = g / Tn                                          # new phase
        # map the new phase to the recorded time: stance [0, sf) → [0, Tst), swing → [Tst, T)
        src = np.where(u < sf, u / sf * Tst, Tst + (u - sf) / (1 - sf) * (T - Tst)) + t[a]
        seg = slice(a, b + 1)
        thi = np.interp(src, t[seg], th[seg])
        hpi = np.interp(src, t[seg], hp[seg])
        thi = th_mean + v.thigh_scale * (thi - th_mean) + v.thigh_offset_deg
        hpi = hp_med + v.hip_scale * (hpi - hp_med)
        if v.swing_hip_drop_m:
            us = np.clip((u - sf) / (1 - sf), 0.0, 1.0)
            hpi = hpi - v.swing_hip_drop_m * np.sin(np.pi * us) ** 2 * (u >= sf)
        ts.append(t0 + g)
        ths.append(thi)
        hps.append(hpi)
        sts.append(u < sf)
        t0 += n / OUT_HZ
    return {"time_s": np.concatenate(ts), "thigh_angle_deg": np.concatenate(ths),
            "hip_height_m": np.concatenate(hps), "stance": np.concatenate(sts)}


def head(data: dict[str, np.ndarray], strides: int) -> dict[str, np.ndarray]:
    """The first ``strides`` whole strides (from the first heel strike)."""
    cuts = _strides(np.asarray(data["stance"]) > 0.5)
    a, b = cuts[0][0], cuts[min(strides, len(cuts)) - 1][2]
    out = {k: np.asarray(x)[a:b + 1].copy() for k, x in data.items()}
    out["time_s"] = out["time_s"] - out["time_s"][0]
    return out


def write_csv(data: dict[str, np.ndarray], path: str | Path, note: str = "") -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        f.write("time_s,thigh_angle_deg,hip_height_m,stance\n")
        for t, th, h, s in zip(data["time_s"], data["thigh_angle_deg"], data["hip_height_m"], data["stance"]):
            f.write(f"{t:.3f},{th:.3f},{h:.4f},{int(bool(s))}\n")
    return path


def stats(data: dict[str, np.ndarray]) -> dict[str, float]:
    """The figures the issue describes a gait by."""
    th, hp = np.asarray(data["thigh_angle_deg"]), np.asarray(data["hip_height_m"])
    cuts = _strides(np.asarray(data["stance"]) > 0.5)
    t = np.asarray(data["time_s"])
    T = np.array([t[b] - t[a] for a, _, b in cuts])
    sf = np.array([(t[o] - t[a]) / (t[b] - t[a]) for a, o, b in cuts])
    return {"strides": len(cuts), "stride_s": float(np.median(T)), "cadence_hz": float(1 / np.median(T)),
            "stance_frac": float(np.median(sf)), "thigh_min_deg": float(np.percentile(th, 0.5)),
            "thigh_max_deg": float(np.percentile(th, 99.5)),
            "hip_excursion_m": float(np.percentile(hp, 95) - np.percentile(hp, 5))}


@dataclass
class Member:
    name: str
    base: str                       # model, young-rt, young-lt
    variant: Variant = field(default_factory=Variant)
    extreme: bool = False           # one of the family's extremes (a test-sized copy goes to the tests)
    derive_offsets_deg: tuple[float, float] = (0.0, 0.0)   # (thigh, shank) IMU offsets of derive_nonan


def members() -> list[Member]:
    """The family: sweeps of each axis on the default user, the young data (both legs), their combinations."""
    V = Variant
    m = [Member("default", "model"),
         Member("hip-2cm", "model", V(hip_scale=0.5)),
         Member("hip-8cm", "model", V(hip_scale=2.0), True),
         Member("hip-10cm", "model", V(hip_scale=2.5), True),
         Member("thigh-12", "model", V(thigh_offset_deg=-12.0), True),
         Member("thigh+12", "model", V(thigh_offset_deg=12.0), True),
         Member("range-0.8", "model", V(thigh_scale=0.8)),
         Member("range-1.2", "model", V(thigh_scale=1.2)),
         Member("cadence-0.8", "model", V(cadence=0.8 / 0.887), True),
         Member("cadence-1.25", "model", V(cadence=1.25 / 0.887), True),
         Member("asym", "model", V(stance_frac=0.55, swing_hip_drop_m=0.015), True),
         Member("young-rt", "young-rt"),
         Member("young-lt", "young-lt"),
         Member("young-slow", "young-rt", V(cadence=0.85)),
         Member("young-fast", "young-rt", V(cadence=1.2)),
         Member("young-thigh-12", "young-rt", V(thigh_offset_deg=-12.0)),
         # the older adult the issue describes: ~8 cm of hip excursion, thigh −27..+29°, asymmetric
         Member("older-like", "young-lt", V(hip_scale=2.0, thigh_offset_deg=-11.0, thigh_scale=1.1, stance_frac=0.58,
                                           swing_hip_drop_m=0.01), True),
         # the same from IMU offsets: thigh −12°, shank −20° before the derivation (7.5 cm of excursion)
         Member("older-offsets", "young-lt", V(stance_frac=0.57), True, (-12.0, -20.0)),
         Member("young-offsets", "young-rt", V(), True, (-12.0, -20.0))]
    return m


def build(member: Member, seed: int = 0) -> dict[str, np.ndarray] | None:
    """The member's gait table, or None when its base needs the shared data and they are absent."""
    if member.base == "model":
        base = from_model(seed=seed)
    else:
        if not NONAN.exists():
            return None
        base = derive_nonan(NONAN, member.base.split("-")[1], *member.derive_offsets_deg)
    return transform(base, member.variant)


def main(argv=None) -> int:
    import argparse
    import json

    ap = argparse.ArgumentParser(description="write the gait family's CSVs (or, with --tests, test-sized extremes)")
    ap.add_argument("--out", default=None, help="directory for the full-length CSVs")
    ap.add_argument("--tests", action="store_true", help=f"write 4-stride extremes into {TEST_DATA}")
    ap.add_argument("--strides", type=int, default=4)
    args = ap.parse_args(argv)
    for mem in members():
        d = build(mem)
        if d is None:
            print(f"{mem.name}: skipped (no {NONAN})")
            continue
        if args.out:
            write_csv(d, Path(args.out) / f"{mem.name}.csv")
        if args.tests and mem.extreme:
            write_csv(head(d, args.strides), TEST_DATA / f"{mem.name}.csv")
        print(json.dumps({"name": mem.name, "variant": mem.variant.label(), **{k: round(v, 3) for k, v in stats(d).items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
