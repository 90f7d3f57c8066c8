"""``swingsafe tune-ekf REC.mcap...``: fit the EKF's parameters against the recordings' truth.

As in the paper (section II-A, last paragraph): the LIDAR's mounting rotation,
the LIDAR-to-IMU translation, and σ_ω, σ_a, σ_ℓ, σ_f are chosen to minimise
the heel/toe RMSE in swing of the re-run estimator against truth (in the true
step frame).  The mounting is fitted as the corrections ``ekf.lidar_rpy_corr_deg``
and ``ekf.lidar_offset_corr_m`` on top of ``leg.lidar_*`` (the rig's nominal
mounting), so the fitted file never moves the simulated sensor.

The search is derivative-free (scipy.optimize, Powell by default) over a
subsample: the first ``--seconds`` of each recording.  Noise σ are searched in
log space.  The report gives the RMSE before and after, on the fitted window
and on the whole recordings, and the written TOML holds the fitted keys.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from services.common.config import Config, ConfigError, to_toml
from services.common.errors import UserError

HELP = "fit the EKF's LIDAR mounting, LIDAR-to-IMU translation and noise σ against truth (writes a TOML config)"

SIGMAS = ("ekf.sigma_gyro_rps", "ekf.sigma_accel_mps2", "ekf.sigma_lidar_m", "ekf.sigma_foot_m")
MOUNT = ("ekf.lidar_rpy_corr_deg", "ekf.lidar_offset_corr_m")


def add_arguments(p) -> None:
    p.add_argument("recordings", nargs="+", metavar="REC.mcap", help="recordings with truth/leg and sensors")
    p.add_argument("--out", metavar="FILE", help="TOML file to write the fitted keys to")
    p.add_argument("--seconds", type=float, default=20.0, help="fit on the first S seconds of each recording")
    p.add_argument("--max-evals", type=int, default=120, help="budget of EKF re-runs")
    p.add_argument("--method", choices=("Powell", "Nelder-Mead"), default="Powell")
    p.add_argument("--only", choices=("all", "noise", "mounting"), default="all", help="which parameters to fit")


class Problem:
    """The fitting objective over pre-extracted recordings."""

    def __init__(self, recs, cfg: Config, only: str = "all"):
        self.recs = recs
        self.base = cfg.copy()
        self.only = only
        # Most observable first: Powell's first line searches get the most evaluations.  For a beam in
        # the sagittal plane that is the pitch and the x / z offsets; roll, yaw and y matter little.
        rpy, off = MOUNT
        main = [(rpy, 1), (off, 0), (off, 2)]
        rest = [(rpy, 0), (rpy, 2), (off, 1)]
        sig = [(k, None) for k in SIGMAS]
        self.names: list[tuple[str, int | None]] = {
            "all": main + sig + rest, "noise": sig, "mounting": main + rest}[only]
        self.evals = 0
        self.best = (math.inf, None)

    def x0(self) -> np.ndarray:
        return np.array([self._enc(k, i, self.base[k] if i is None else self.base[k][i]) for k, i in self.names])

    def _enc(self, k, i, v):
        return math.log(v) if i is None else (v if k.endswith("deg") else v * 100.0)   # cm, deg: similar steps

    def _dec(self, k, i, z):
        return math.exp(z) if i is None else (z if k.endswith("deg") else z / 100.0)

    def config(self, x) -> Config:
        """Candidate values, clipped into each key's valid range."""
        cfg = self.base.copy()
        vals = {}
        for (k, i), z in zip(self.names, x):
            p = cfg.param(k)
            v = self._dec(k, i, float(z))
            lo = p.lo if p.lo is not None else -math.inf
            hi = p.hi if p.hi is not None else math.inf
            v = min(max(v, lo), hi)
            if i is None:
                vals[k] = v
            else:
                vals.setdefault(k, list(cfg[k]))[i] = v
        cfg.update(vals)
        return cfg

    def rmse(self, cfg: Config, full: bool = False) -> float:
        from services.estimation.offline import rmse_samples, run_samples

        sq, n = 0.0, 0
        for r in self.recs:
            s = r["full"] if full else r["fit"]
            est = run_samples(s, cfg)
            v, m = rmse_samples(est, s)
            if m:
                sq += (v / 1000.0) ** 2 * m
                n += m
        return math.sqrt(sq / n) * 1000.0 if n else math.nan

    def __call__(self, x) -> float:
        self.evals += 1
        try:
            v = self.rmse(self.config(x))
        except (ConfigError, ValueError, FloatingPointError):
            v = math.inf
        if not math.isfinite(v):
            v = 1e6
        if v < self.best[0]:
            self.best = (v, np.array(x, float))
        return v


def load(paths, seconds: float):
    from services.common import mcap_io
    from services.estimation.offline import INPUT_TOPICS, extract_samples

    from services.common import progress

    recs = []
    for path in progress.each_file(paths, "reading recordings"):
        if not Path(path).exists():
            raise UserError(f"{path}: no such recording")
        try:
            msgs = list(mcap_io.read_messages(path, topics=INPUT_TOPICS))
        except Exception as e:  # noqa: BLE001 - a corrupt file is a user error with its name
            raise UserError(f"{path}: cannot read the recording ({type(e).__name__}: {e})") from None
        full = extract_samples(msgs)
        if full["t"].size == 0:
            raise UserError(f"{path}: no sensor samples")
        if not full["has_truth"]:
            raise UserError(f"{path}: no truth/leg (tune-ekf needs ground truth: a simulated recording)")
        t0 = full["t"][0]
        fit = {k: (v[full["t"] < t0 + seconds] if isinstance(v, np.ndarray) and v.shape[:1] == full["t"].shape
                   else v) for k, v in full.items()}
        recs.append({"path": str(path), "full": full, "fit": fit})
    return recs


def run(args, cfg) -> int:
    from scipy.optimize import minimize

    if not (args.seconds > 0) or args.max_evals < 1:
        raise UserError("--seconds must be positive and --max-evals at least 1")
    recs = load(args.recordings, args.seconds)
    prob = Problem(recs, cfg, args.only)
    x0 = prob.x0()
    t0 = time.monotonic()
    before = prob(x0)
    print(f"tune-ekf: {len(recs)} recording(s), fitting {len(prob.names)} values on the first {args.seconds:g} s "
          f"(heel/toe RMSE in swing before: {before:.1f} mm)", file=sys.stderr)
    opts = {"maxfev": args.max_evals, "xtol": 1e-2, "ftol": 1e-3} if args.method == "Powell" else \
        {"maxfev": args.max_evals, "xatol": 1e-2, "fatol": 1e-2}
    from services.common import progress

    # the bar counts EKF runs against --max-evals, the optimiser's budget (it may stop earlier)
    with progress.bar(total=args.max_evals, desc="fitting the EKF", unit="EKF run") as b:
        def objective(x):
            v = prob(x)
            b.update(1)
            b.set_postfix_str(f"best {prob.best[0]:.1f} mm", refresh=False)
            return v

        minimize(objective, x0, method=args.method, options=opts)
    after, xb = prob.best
    fitted = prob.config(xb)
    with progress.working("whole recordings, before and after"):
        full_before = prob.rmse(cfg, full=True)
        full_after = prob.rmse(fitted, full=True)
    keys = sorted({k for k, _ in prob.names})
    values = {k: fitted[k] for k in keys}
    print(f"heel/toe RMSE in swing, fit window: {before:.1f} -> {after:.1f} mm; whole recordings: "
          f"{full_before:.1f} -> {full_after:.1f} mm ({prob.evals} EKF runs, {time.monotonic() - t0:.0f} s)")
    for k in keys:
        print(f"  {k} = {values[k]!r}  (was {cfg[k]!r})")
    if args.out:
        text = (f"# swingsafe tune-ekf on {', '.join(r['path'] for r in recs)}\n"
                f"# heel/toe RMSE in swing: {full_before:.2f} mm -> {full_after:.2f} mm\n"
                + to_toml(values, cfg._reg))
        try:
            Path(args.out).write_text(text)
        except OSError as e:
            raise UserError(f"--out {args.out}: {e.strerror}") from None
        print(f"wrote {args.out}")
    return 0
