"""Child-process programs for the recorder's process-level tests.

``loadgen ENDPOINT SECONDS``: a node on the real runtime (run_live, zenoh client) that publishes
the 1 kHz topics (sensors/imu, lidar, joints, load, truth/leg, estimate/leg) at full rate once the
recorder's subscription is matched, for SECONDS, then stops publishing but keeps its 2 Hz status
with the final ``pub.<topic>`` counters; it prints one JSON line with the counts when done.
"""
from __future__ import annotations

import json
import sys
import time

from schemas import messages as m
from services.common.config import Config
from services.common.runtime import Node, run_live

TOPICS = ["sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load", "truth/leg", "estimate/leg"]


def _msgs(t: float, i: int):
    z = [0.0, 0.0, 0.9]
    return {
        "sensors/imu": m.Imu(t=t, gyro=[0.1, 0.2, 0.3], accel=[0.0, 0.0, 9.81]),
        "sensors/lidar": m.Lidar(t=t, range_m=0.8, valid=True),
        "sensors/joints": m.Joints(t=t, knee_deg=float(i % 60), knee_vel_dps=0.0, ankle_deg=0.0, ankle_vel_dps=0.0),
        "sensors/load": m.Load(t=t, force_n=[0.0, 0.0, 700.0]),
        "truth/leg": m.TruthLeg(t=t, phase="stance", swing=i // 1000, controller="minjerk", hip=z, knee=z, ankle=z,
                                heel=z, toe=z, thigh_angle_deg=0.0, hip_height_m=0.9, knee_deg=0.0, ankle_deg=0.0,
                                grf_n=[0.0, 0.0, 700.0]),
        "estimate/leg": m.EstimateLeg(t=t, q=[1, 0, 0, 0], p=z, v=[0, 0, 0], hip=z, knee=z, ankle=z, heel=z, toe=z,
                                      thigh_angle_deg=0.0, hip_height_m=0.9, cov_diag=[0.0] * 10),
    }


class LoadGen(Node):
    name = "acquisition"
    tick_hz = 1000.0
    seconds = 5.0

    def setup(self):
        self.pubs = {n: self.publisher(n) for n in TOPICS}
        self.i = 0
        self.started = None
        self.done = False

    def tick(self):
        if self.done:
            return
        if self.started is None:
            if not all(p._pub.matching_status.matching for p in self.pubs.values()):
                return
            self.started = time.monotonic()
            print(json.dumps({"started_wall": time.time()}), flush=True)
        t = self.i * 1e-3
        for n, msg in _msgs(t, self.i).items():
            self.pubs[n].put(msg)
        self.last_t = t
        self.i += 1
        if self.i >= int(self.seconds * 1000):
            self.done = True
            print(json.dumps({"done": {f"pub.{n}": p.count for n, p in self.pubs.items()}, "wall": time.time()}),
                  flush=True)

    def counters(self):
        c = {f"pub.{n}": float(p.count) for n, p in self.pubs.items()}
        c["done"] = 1.0 if self.done else 0.0
        return c


def loadgen(endpoint: str, seconds: float) -> None:
    cfg = Config()
    cfg.set("bus.mode", "client")
    cfg.set("bus.connect", endpoint)
    LoadGen.seconds = seconds
    run_live(LoadGen, cfg, stop=None)


if __name__ == "__main__":
    {"loadgen": lambda: loadgen(sys.argv[2], float(sys.argv[3]))}[sys.argv[1]]()
