"""The GP model of the default user, trained at the first `swingsafe up`.

``python -m services.lab.train_default --out MODEL [--minutes M] [--config F] [--set k=v ...]``
simulates M minutes of minimum-jerk walking of the default (calibrated) user with the
lab's configuration, trains the hip predictor on it, and moves the model into place
atomically, so a half-written model is never loaded.  The settings trade a little
accuracy for a first start of about a minute (``gp.max_opt_points``, ``gp.maxiter``);
retrain with ``swingsafe train-gp`` on real sessions for the real thing.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

FAST_FIT = ["gp.max_opt_points=1500", "gp.maxiter=60"]


def main(argv: list[str] | None = None) -> int:
    from services.cli import main as cli

    ap = argparse.ArgumentParser(prog="python -m services.lab.train_default")
    ap.add_argument("--out", required=True)
    ap.add_argument("--minutes", type=float, default=0.5)
    ap.add_argument("--config", default=None)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    common = (["--config", a.config] if a.config else []) + [x for s in a.sets for x in ("--set", s)]
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".gp-train-") as tmp:
        rec = Path(tmp) / "walk.mcap"
        model = Path(tmp) / "model.json"
        rc = cli(["simulate", "--minutes", str(a.minutes), "--controller", "minjerk", "--seed", "0",
                  "--out", str(rec), "--no-progress", *common])
        if rc != 0 or not rec.exists():
            print(f"train_default: simulate failed ({rc})", file=sys.stderr)
            return rc or 1
        fit = [x for s in FAST_FIT for x in ("--set", s)]
        rc = cli(["train-gp", str(rec), "--out", str(model), *common, *fit])
        if rc != 0 or not model.exists():
            print(f"train_default: train-gp failed ({rc})", file=sys.stderr)
            return rc or 1
        os.replace(model, out)
    print(f"train_default: {out} in {time.monotonic() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
