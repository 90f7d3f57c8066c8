"""A family of user gaits to test the rig, the EKF and the planner against (issue 14).

Every member is a user-gait CSV table (ARCHITECTURE.md: ``time_s, thigh_angle_deg, hip_height_m,
stance``) built from what this machine has:

* the calibrated default user (:class:`~services.acquisition.gait_model.GaitModel`), sampled;
* the NONAN young adult of ``gait/nonan_healthy_young.csv`` in the reference data folder (outside the
  project; given as ``--data DIR``), derived exactly as that folder's ``gait/user_gait_example.csv`` was
  (its README), for the right *or the left* leg (:func:`derive_nonan`);

each then re-timed (cadence), offset and scaled (thigh offset and range, hip-height excursion) and
made asymmetric (a shorter prosthesis-side stance, the hip lower in that side's swing, at mid- or late
swing) by :func:`transform`.  :func:`members` lists the members the bench runs (``bench/bench_users.py``).

**Held-out members** (``Member.held_out``, issue 22): the failure signature of two real walkers' gaits
that the baseline of issue 14 tripped on — late-swing thigh flexion limited to +24…29°, the hip
1.5–3 cm below the straight-leg (mid-stance) height at 55–75 % of swing, stance 60–61 %,
0.95–1.12 strides/s, hip excursion 3.5–8 cm (:func:`signature` measures these).  Nothing is tuned on
them (the baseline search runs per user on that user's own strides; the defaults and the bench's
choices are made on the other members); they are reported separately.

The reference data never go into the project:
``python -m services.acquisition.gait_family --data DIR --tests`` writes *test-sized* derived gaits (a few
strides, numbers only) for the family's extremes into ``tests/acquisition/data/``; without ``--data``
only the members made from the default user are built.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

NONAN_FILE = Path("gait") / "nonan_healthy_young.csv"     # inside the reference data folder (--data DIR)
EXAMPLE_FILE = Path("gait") / "user_gait_example.csv"
TEST_DATA = Path(__file__).resolve().parents[2] / "tests" / "acquisition" / "data"
OUT_HZ = 200.0

# The README's stance-leg projection (metres).
_THIGH_L, _SHANK_L, _ANKLE_H, _HEEL_R, _TOE_R = 0.43, 0.43, 0.08, 0.06, 0.17


def _lowpass(x: np.ndarray, fs: float, fc: float = 8.0) -> np.ndarray:
    from scipy.signal import butter, filtfilt

    b, a = butter(2, fc / (fs / 2.0))
    return filtfilt(b, a, x)


def nonan_path(data_dir: str | Path | None) -> Path | None:
    """The NONAN file in the reference data folder ``data_dir``, or None when it is not given or not there."""
    if not data_dir:
        return None
    p = Path(data_dir) / NONAN_FILE
    return p if p.exists() else None


def derive_nonan(path: str | Path, leg: str = "rt", thigh_offset_deg: float = 0.0,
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
    swing_hip_drop_m: float = 0.0   # the hip lower by this in the prosthesis side's swing (asymmetry)
    swing_hip_drop_at: float = 0.5  # ... deepest at this fraction of that swing (0.5: mid-swing)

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
            parts.append(f"swing hip −{100 * self.swing_hip_drop_m:g} cm"
                         + (f" at {100 * self.swing_hip_drop_at:g}%" if self.swing_hip_drop_at != 0.5 else ""))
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
            # sin² over the swing, its peak moved to swing_hip_drop_at (a piecewise-linear phase map: C¹,
            # the profile's slope is zero at the joint)
            at = float(np.clip(v.swing_hip_drop_at, 0.05, 0.95))
            w = np.where(us < at, 0.5 * us / at, 0.5 + 0.5 * (us - at) / (1 - at))
            hpi = hpi - v.swing_hip_drop_m * np.sin(np.pi * w) ** 2 * (u >= sf)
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

def signature(data: dict[str, np.ndarray]) -> dict[str, float]:
    """The failure signature of issue 22, per stride then the median over strides.

    * ``late_swing_thigh_deg``: the largest thigh flexion in the second half of the swing;
    * ``late_hip_below_m``: how far the hip is below the straight-leg height at 55–75 % of swing (the lowest
      sample there), the straight-leg height being the median hip height at single-support mid-stance
      (30–70 % of stance), where a gait table's hip height is the stance leg's length.
    """
    t, th, hp = (np.asarray(data[k], float) for k in ("time_s", "thigh_angle_deg", "hip_height_m"))
    late, below = [], []
    for a, o, b in _strides(np.asarray(data["stance"]) > 0.5):
        u = (t[o:b] - t[o]) / (t[b] - t[o])
        late.append(float(np.max(th[o:b][u >= 0.5])))
        straight = float(np.median(hp[a + int(0.3 * (o - a)):a + int(0.7 * (o - a)) + 1]))
        m = (u >= 0.55) & (u <= 0.75)
        below.append(straight - float(np.min(hp[o:b][m])))
    return {"late_swing_thigh_deg": float(np.median(late)), "late_hip_below_m": float(np.median(below))}


@dataclass
class Member:
    name: str
    base: str                       # model, young-rt, young-lt
    variant: Variant = field(default_factory=Variant)
    extreme: bool = False           # one of the family's extremes (a test-sized copy goes to the tests)
    derive_offsets_deg: tuple[float, float] = (0.0, 0.0)   # (thigh, shank) IMU offsets of derive_nonan
    held_out: bool = False          # a failure-signature member: never tuned on, reported separately (issue 22)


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
         Member("young-offsets", "young-rt", V(), True, (-12.0, -20.0)),
         # held out (issue 22): the failure signature of the middle-aged and the older walker.  The young data,
         # thigh range compressed about a mean near the reference walker's (late-swing flexion +24…29°, as
         # those walkers reach), the shank IMU offset's lower stance hip, and the hip lower at 60–70 % of
         # the prosthesis side's swing (the other leg's flexed late stance), re-timed to their cadences.
         *SIGNATURE_MEMBERS]
    return m


V_ = Variant
SIGNATURE_MEMBERS = [
    Member("late-low-mid", "young-rt", V_(cadence=1.12 / 0.885, thigh_scale=0.85, thigh_offset_deg=-5.0,
                                          stance_frac=0.605, swing_hip_drop_m=0.02, swing_hip_drop_at=0.65),
           True, (0.0, -15.0), held_out=True),
    Member("late-low-old", "young-lt", V_(cadence=0.95 / 0.885, thigh_scale=0.8, thigh_offset_deg=-6.0, hip_scale=1.9,
                                          stance_frac=0.61, swing_hip_drop_m=0.015, swing_hip_drop_at=0.72),
           True, (0.0, -15.0), held_out=True),
    Member("late-low-mid-lt", "young-lt", V_(cadence=1.05 / 0.885, thigh_scale=0.85, thigh_offset_deg=-7.0, hip_scale=1.15,
                                             stance_frac=0.60, swing_hip_drop_m=0.025, swing_hip_drop_at=0.6),
           False, (0.0, -15.0), held_out=True),
    Member("late-low-old-rt", "young-rt", V_(cadence=1.0 / 0.885, thigh_scale=0.8, thigh_offset_deg=-4.0, hip_scale=1.6,
                                             stance_frac=0.61, swing_hip_drop_m=0.01, swing_hip_drop_at=0.72),
           False, (0.0, -15.0), held_out=True),
]


def build(member: Member, seed: int = 0, data_dir: str | Path | None = None) -> dict[str, np.ndarray] | None:
    """The member's gait table, or None when its base needs the reference data folder and ``data_dir`` does
    not hold it."""
    if member.base == "model":
        base = from_model(seed=seed)
    else:
        path = nonan_path(data_dir)
        if path is None:
            return None
        base = derive_nonan(path, member.base.split("-")[1], *member.derive_offsets_deg)
    return transform(base, member.variant)


def main(argv=None) -> int:
    import argparse
    import json

    ap = argparse.ArgumentParser(description="write the gait family's CSVs (or, with --tests, test-sized extremes)")
    ap.add_argument("--data", default=None, metavar="DIR",
                    help=f"the reference data folder (holding {NONAN_FILE}); without it only the members made "
                         "from the default user are built")
    ap.add_argument("--out", default=None, help="directory for the full-length CSVs")
    ap.add_argument("--tests", action="store_true", help=f"write 4-stride extremes into {TEST_DATA}")
    ap.add_argument("--strides", type=int, default=4)
    args = ap.parse_args(argv)
    if args.data is not None and nonan_path(args.data) is None:
        ap.error(f"--data {args.data}: no {NONAN_FILE} there")
    for mem in members():
        d = build(mem, data_dir=args.data)
        if d is None:
            print(f"{mem.name}: skipped (needs --data DIR with {NONAN_FILE})")
            continue
        if args.out:
            write_csv(d, Path(args.out) / f"{mem.name}.csv")
        if args.tests and mem.extreme:
            write_csv(head(d, args.strides), TEST_DATA / f"{mem.name}.csv")
        print(json.dumps({"name": mem.name, "variant": mem.variant.label(), "held_out": mem.held_out,
                          **{k: round(v, 3) for k, v in {**stats(d), **signature(d)}.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
