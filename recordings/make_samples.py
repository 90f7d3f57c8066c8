"""Make the sample sessions of ``recordings/samples/`` (recordings/README.md, "Sample sessions").

    .venv/bin/python recordings/make_samples.py [--out recordings/samples] [--seed 7]

1. a 30 s minimum-jerk session to train the hip predictor on (``swingsafe simulate`` + ``train-gp``,
   in a temporary folder);
2. ``ab_trips_20s.mcap``: 20 s of ``simulate --controller ab --trip-elicitation --gp MODEL``, the first
   seed from ``--seed`` on whose session has at least one trip;
3. ``walking_10s.mcap``: 10 s of normal walking (``simulate --controller minjerk``, no elicitation).

Each is then rewritten at zstd level 19 (``mcap_io.rewrite``: the same records, smaller for the
repository; a recording session writes level 1, see bench/bench_mcap.py).  Deterministic for a seed.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _swingsafe(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT, check=True)


def _summary(path: Path) -> dict:
    from services.common import mcap_io

    return {k: json.loads(v) for k, v in mcap_io.read_metadata(path)["swingsafe.simulate.summary"].items()}


def _pack(src: Path, dst: Path, how: str) -> None:
    from services.common import mcap_io

    mcap_io.rewrite(src, dst, zstd_level=19, metadata={"sample": {
        "made_by": "recordings/make_samples.py", "how": how}})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "recordings" / "samples"))
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        _swingsafe("simulate", "--minutes", "0.5", "--controller", "minjerk", "--seed", str(args.seed),
                   "--out", str(d / "train.mcap"), "--no-progress")
        _swingsafe("train-gp", str(d / "train.mcap"), "--out", str(d / "gp.json"))
        for seed in range(args.seed, args.seed + 10):
            ab = d / "ab.mcap"
            _swingsafe("simulate", "--minutes", str(20 / 60), "--controller", "ab", "--trip-elicitation",
                       "--gp", str(d / "gp.json"), "--seed", str(seed), "--out", str(ab), "--no-progress")
            s = _summary(ab)
            if s["tripped_swings"] >= 1:
                break
        else:
            raise SystemExit("no seed in 10 gave a trip")
        _pack(ab, out / "ab_trips_20s.mcap",
              f"swingsafe simulate --minutes 0.3333 --controller ab --trip-elicitation --gp MODEL --seed {seed} "
              f"(MODEL: train-gp on simulate --minutes 0.5 --controller minjerk --seed {args.seed})")
        walk = d / "walk.mcap"
        _swingsafe("simulate", "--minutes", str(10 / 60), "--controller", "minjerk", "--seed", str(args.seed),
                   "--out", str(walk), "--no-progress")
        _pack(walk, out / "walking_10s.mcap",
              f"swingsafe simulate --minutes 0.1667 --controller minjerk --seed {args.seed}")
    for p in sorted(out.glob("*.mcap")):
        print(f"{p}: {p.stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
