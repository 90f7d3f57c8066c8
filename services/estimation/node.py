"""The estimation service: a thin shell around :class:`~services.estimation.runner.EstimationRunner`.

Subscribes to the four sensor topics and ``gait/events``; publishes
``estimate/leg`` once per completed 1 kHz sample set, stamped with the
sample's rig time (``t`` = ``sensor_t``).  Every ``ekf.*`` key with
``tunable=True`` is live-tunable (noises, gates, load thresholds, and
``ekf.use_lidar`` to switch the LIDAR update off and on).  The heartbeat
carries the EKF's counters (rejections, gated innovations, divergences,
re-initialisations) and the step time p50 / p99 in µs.
"""
from __future__ import annotations

from typing import Any

from services.common.runtime import Node
from services.estimation.runner import EstimationRunner


class EstimationNode(Node):
    name = "estimation"
    tick_hz = None

    def setup(self) -> None:
        self.runner = EstimationRunner(self.cfg)
        self.pub = self.publisher("estimate/leg")
        self.published = 0
        for name in ("sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load"):
            self.subscribe(name, self.on_sensor)
        self.subscribe("gait/events", self.runner.on_event)

    def on_sensor(self, m) -> None:
        for e in self.runner.on_message(m):
            self.pub.put(e)
            self.published += 1
        ekf = self.runner.ekf
        if ekf.diverged:
            self.set_state("degraded", f"EKF diverged ({ekf.why_diverged}); re-initialising at the next stance")
        elif self.state != "ok":
            self.set_state("ok")

    def on_params(self, changed: dict[str, Any]) -> None:
        self.runner.set_config(self.cfg)

    def counters(self) -> dict[str, float]:
        c = self.runner.counters()
        c["published.estimate/leg"] = float(self.published)
        return c
