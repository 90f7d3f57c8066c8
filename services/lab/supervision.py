"""Supervision of a planned lab: the children (:class:`~services.lab.supervisor.Supervisor`),
the deferred start after the first-start GP training, the ``status/lab`` heartbeat
(:class:`LabStatus`), the children's pids in ``lab.json``, and the staged stop.
"""
from __future__ import annotations

import os
import sys
import time


class LabStatus:
    """The supervisor's heartbeat on ``status/lab``: per-service restarts and liveness, the last crash."""

    def __init__(self, plan: LabPlan, on_status=None):
        self.plan = plan
        self.bus = None
        self.pub = None
        self.last_error = ""
        self.crashes = 0
        self.on_status = on_status            # heartbeats of the services (the dashboard's port)

    def open(self) -> None:
        from services.common.bus import Bus

        c = self.plan.cfg.copy()
        c.update(self.plan.bus_overrides("lab"))
        try:
            self.bus = Bus.from_config(c, "lab")
            self.pub = self.bus.publisher("status/lab")
            if self.on_status is not None:
                self.bus.subscribe("status/dashboard", self.on_status)
        except Exception as e:  # noqa: BLE001 - the lab runs without its heartbeat rather than not at all
            print(f"swingsafe up: status/lab unavailable: {e}", file=sys.stderr)
            self.bus = None

    def poll(self) -> None:
        if self.bus is not None:
            try:
                self.bus.poll(0)
            except Exception:  # noqa: BLE001 - a bad heartbeat must not stop supervision
                pass

    def event(self, ev) -> None:
        if ev.kind == "exit" and ev.name == "gp-train" and ev.returncode == 0:
            return                      # a one-shot that finished, not a crash
        if ev.kind == "exit":
            self.crashes += 1
            self.last_error = ev.describe()
            print(f"swingsafe up: {self.last_error}", file=sys.stderr, flush=True)
        elif ev.kind == "restart_scheduled":
            print(f"swingsafe up: {ev.describe()}", file=sys.stderr, flush=True)

    def publish(self, sup, stopping: bool = False) -> None:
        if self.pub is None:
            return
        from schemas.messages import Status

        st = sup.status()
        counters: dict[str, float] = {"crashes": float(self.crashes)}
        if "gp-train" in st:
            counters["gp_training"] = 1.0 if st.pop("gp-train")["alive"] else 0.0
        for n, s in st.items():
            counters[f"restarts.{n}"] = float(s["restarts"])
            counters[f"alive.{n}"] = 1.0 if s["alive"] else 0.0
        down = [n for n, s in st.items() if not s["alive"]]
        state = "degraded" if down else "ok"
        if stopping:
            state = "stopping"
        try:
            self.pub.put(Status(service="lab", t=0.0, wall_time=time.time(), rate_hz=0.0, lateness_ms=0.0,
                                drops=0, last_error=self.last_error, state=state, counters=counters,
                                pid=os.getpid()))
        except Exception:  # noqa: BLE001
            pass

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()
            self.bus = None


def supervise(plan, sup, status: LabStatus, ann, should_stop, max_s: float | None, lock=None) -> None:
    """Run the lab until ``should_stop()`` (or ``max_s``): restarts, deferred starts, heartbeats."""
    cfg = plan.cfg
    hb = 1.0 / cfg["lab.status_hz"]
    next_hb = [time.monotonic()]
    gp_done = [not plan.gp_train]
    next_dash = [0.0]
    pids: list[dict] = [{}]

    def tick():
        if not gp_done[0]:
            c = sup.children["gp-train"]
            if c.proc is None and c.last_returncode is not None:
                gp_done[0] = True
                if c.last_returncode == 0 and plan.gp_model.exists():
                    ann.say(f"GP model ready ({plan.gp_model}); starting the control services")
                else:
                    ann.say(f"GP training failed (exit {c.last_returncode}); see "
                            f"{plan.log_dir / 'gp-train.log'}; starting without a model", error=True)
                for child, service, rig in plan.children():
                    if sup.children[child].spec.deferred:
                        plan.child_config(child, rig)          # now with gp.model_path
                        sup.start_child(child)
        now = time.monotonic()
        if ann.dash is not None and now >= next_dash[0]:
            next_dash[0] = now + 0.1
            status.poll()
            ann.poll()
        if now >= next_hb[0]:
            next_hb[0] = now + hb
            status.publish(sup)
            if lock is not None and sup.pids() != pids[0]:     # for `swingsafe status`
                pids[0] = sup.pids()
                lock.update(children=pids[0])

    sup.run(should_stop, period_s=0.02, tick=tick, max_s=max_s)


def stop(plan, sup, status: LabStatus, ann, t0: float) -> dict:
    """Stop everything within ``lab.stop_timeout_s`` of ``t0`` (the signal): services, then the router."""
    ann.stopping()
    status.publish(sup, stopping=True)
    status.close()
    budget = plan.cfg["lab.stop_timeout_s"] - (time.monotonic() - t0)
    return sup.stop(max(0.3, budget))
