"""``swingsafe calibrate --source osl --config leg.toml --out leg.toml``: the leg's standing trial.

On the leg's computer (its environment, ``.venv-osl``), with the user standing still: the joints
are held where they are at the stance impedance, the SDK devices are read for ``--seconds`` in the
SDK's soft real-time loop, and the encoder zeros and the IMU's roll and pitch are fitted
(:mod:`services.acquisition.osl.calibrate`).  The leg's TOML is written back with the fitted
keys (``--out``; the file given by ``--config`` is left as it was unless it is the same path).
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

from services.common.config import read_toml, to_toml
from services.common.errors import UserError

HELP = "calibrate an Open Source Leg from a standing trial (encoder zeros, IMU mounting) into its TOML"


def add_arguments(p) -> None:
    p.add_argument("--source", choices=("osl",), required=True, help="what to calibrate: osl (the Open Source Leg)")
    p.add_argument("--seconds", type=float, default=5.0, help="length of the standing trial")
    p.add_argument("--out", metavar="FILE", required=True, help="the leg's TOML to write (with the fitted keys)")


def _hold_and_read(cfg, n: int):
    try:
        from opensourceleg.utilities import SoftRealtimeLoop

        from services.acquisition.osl.devices import LegDevices
        from services.acquisition.osl.feed import Feed
    except ModuleNotFoundError as e:
        raise UserError(f"needs the leg's environment ({e.name} is missing): run it with .venv-osl "
                        "(`make venv-osl`)") from None
    dev = LegDevices(cfg)
    feed = Feed(cfg["osl.offline_feed"]) if cfg["osl.offline"] and cfg["osl.offline_feed"] else None
    rows = {"k": [], "a": [], "acc": [], "gyro": []}
    dev.start()
    try:
        hold = {j: None for j in ("knee", "ankle")}
        ticks = range(n) if cfg["osl.offline"] else SoftRealtimeLoop(dt=0.001, report=False, fade=0.0)
        for i, _ in enumerate(ticks):
            if i >= n:
                break
            if feed is not None:
                r = feed.next()
                if r is None:
                    break
                dev.feed(r)
            r = dev.read()
            for j, pos in (("knee", r.knee_motor_rad), ("ankle", r.ankle_motor_rad)):
                if hold[j] is None and math.isfinite(pos):
                    hold[j] = pos                     # hold where it stands (the zero is what we are after)
                if hold[j] is not None:
                    dev.impedance(j, hold[j], cfg[f"osl.stance_{j}_stiffness_nm_per_rad"], cfg[f"osl.{j}_damping_nms_per_rad"])
            rows["k"].append(r.knee_enc_rad)
            rows["a"].append(r.ankle_enc_rad)
            rows["acc"].append(r.acc)
            rows["gyro"].append(r.gyro)
    finally:
        dev.stop()
    return rows


def run(args, cfg) -> int:
    from services.acquisition.osl.calibrate import fit_standing

    if not (0.1 <= args.seconds <= 120):
        raise UserError(f"--seconds {args.seconds}: between 0.1 and 120")
    rows = _hold_and_read(cfg, int(round(args.seconds * 1000)))
    fit = fit_standing(rows["k"], rows["a"], rows["acc"], rows["gyro"], cfg)
    fitted = {"osl.knee_encoder_zero_deg": round(fit.knee_zero_deg, 4), "osl.ankle_encoder_zero_deg": round(fit.ankle_zero_deg, 4),
              "leg.imu_rpy_deg": [round(v, 4) for v in fit.imu_rpy_deg]}
    values = dict(read_toml(args.config)) if args.config else {}
    values.update(fitted)
    for k, v in fitted.items():
        cfg.set(k, v)                           # validated as any configuration value
    out = Path(args.out)
    out.write_text("# an Open Source Leg's configuration; fitted by `swingsafe calibrate --source osl`\n" +
                   to_toml(values, cfg._reg))
    print(f"standing trial: {fit.samples} samples; knee zero {fit.knee_zero_deg:.3f}°, ankle zero "
          f"{fit.ankle_zero_deg:.3f}°; IMU roll {fit.imu_rpy_deg[0]:.2f}°, pitch {fit.imu_rpy_deg[1]:.2f}° "
          f"(yaw {fit.imu_rpy_deg[2]:.2f}° kept); gravity {fit.accel_norm_m_s2:.3f} m/s², fit residual "
          f"{fit.gravity_residual_deg:.3f}°; gyro bias {', '.join(f'{b:.4f}' for b in fit.gyro_bias_rad_s)} rad/s")
    print(f"wrote {out}", file=sys.stderr)
    return 0
