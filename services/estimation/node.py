"""The estimation service: a thin shell around :class:`~services.estimation.runner.EstimationRunner`.

Subscribes to ``sensors/batch`` (each tick's IMU, LIDAR, encoders and load cell as one
frame, 10 frames at 100 Hz) and ``gait/events``; steps the EKF on each frame in turn and
sends their estimates as one ``estimate/batch`` (one batch out per batch in, so the newest
sample is the pose of the tick the rig sent the batch on, stamped with its rig time, ``t`` =
``sensor_t``): the planner and the predictor get a fresh pose at the rate they work at, and
the recorder every sample.  Every ``ekf.*`` key with ``tunable=True`` is live-tunable (noises,
gates, load thresholds, and ``ekf.use_lidar`` to switch the LIDAR update off and on).  The
heartbeat carries the EKF's counters (rejections, gated innovations, divergences,
re-initialisations), the step time p50 / p99 in µs, and the degraded episodes.

A diverged EKF makes the state ``degraded`` until it re-initialises at the next
stance: one *episode*.  Each episode is logged once, with the episode count,
and at most once per ``DEGRADED_LOG_EVERY_S`` of rig time (a run that keeps
diverging reports how many episodes were not logged); the counters
``degraded_episodes``, ``degraded_samples`` and ``degraded_unlogged`` are in
the status.
"""
from __future__ import annotations

import math
from typing import Any

from schemas.messages import EstimateBatch, SensorBatch
from services.common.runtime import Node
from services.estimation.runner import EstimationRunner

DEGRADED_LOG_EVERY_S = 10.0     # rig time between two logged degraded episodes


class EstimationNode(Node):
    name = "estimation"
    tick_hz = None

    def setup(self) -> None:
        self.runner = EstimationRunner(self.cfg)
        self.pub = self.publisher("estimate/batch")
        self.batches = 0
        self.published = 0
        self.degraded_episodes = 0
        self.degraded_samples = 0
        self.degraded_unlogged = 0
        self._degraded = False
        self._episode_steps0 = 0
        self._last_log_t = -math.inf
        self.subscribe("sensors/batch", self.on_sensors)
        self.subscribe("gait/events", self.runner.on_event)

    def on_sensors(self, b: SensorBatch) -> None:
        out = []
        for e, diverged, steps in self.runner.on_frames(b.frames):     # one compiled call per batch
            out.append(e)
            if diverged != self._degraded:
                self._episode(e.t, diverged, steps)
        if out:
            self.pub.put(EstimateBatch(t=out[-1].t, samples=out))
            self.published += len(out)
            self.batches += 1

    def _episode(self, t: float, diverged: bool | None = None, steps: int | None = None) -> None:
        """A degraded episode starts (the EKF diverged) or ends (it re-initialised) at sample ``t``, the
        filter's ``steps``-th (by default: the filter's state now)."""
        ekf = self.runner.ekf
        if diverged is None:
            diverged, steps = ekf.diverged, ekf.counters["steps"]
        if diverged:
            self._degraded = True
            self.degraded_episodes += 1
            self._episode_steps0 = steps
            why = f"EKF diverged ({ekf.why_diverged}); re-initialising at the next stance"
            # Set directly, not with set_state (which logs every change): the report below is rate-limited.
            self.state, self.state_why = "degraded", why
            if not (t - self._last_log_t < DEGRADED_LOG_EVERY_S):
                more = f", {self.degraded_unlogged} more since the last report" if self.degraded_unlogged else ""
                self.log.warning("state degraded: %s (episode %d%s)", why, self.degraded_episodes, more)
                self._last_log_t = t
                self.degraded_unlogged = 0
            else:
                self.degraded_unlogged += 1
        else:
            self._degraded = False
            self.degraded_samples += steps - self._episode_steps0
            self.state, self.state_why = "ok", ""

    def on_params(self, changed: dict[str, Any]) -> None:
        self.runner.set_config(self.cfg)

    def counters(self) -> dict[str, float]:
        c = self.runner.counters()
        c["published.estimate/leg"] = float(self.published)
        c["published.estimate/batch"] = float(self.batches)
        running = self.runner.ekf.counters["steps"] - self._episode_steps0 if self._degraded else 0
        c["degraded_episodes"] = float(self.degraded_episodes)
        c["degraded_samples"] = float(self.degraded_samples + running)
        c["degraded_unlogged"] = float(self.degraded_unlogged)
        return c
