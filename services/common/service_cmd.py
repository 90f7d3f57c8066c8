"""``swingsafe service NAME``: run one service as its own process over Zenoh (used by ``up`` and the containers)."""
from __future__ import annotations

import importlib
import logging

from services.common.errors import UserError

HELP = "run one service as a process over Zenoh (acquisition, estimation, prediction, planning, recorder, dashboard)"

# service name → "module:NodeClass"
NODES = {
    "acquisition": "services.acquisition.node:AcquisitionNode",
    "estimation": "services.estimation.node:EstimationNode",
    "prediction": "services.prediction.node:PredictionNode",
    "planning": "services.planning.node:PlanningNode",
    "recorder": "services.recorder.node:RecorderNode",
    "dashboard": "web.dashboard:DashboardNode",
}


def node_class(name: str):
    if name not in NODES:
        raise UserError(f"unknown service {name!r}; one of {', '.join(NODES)}")
    mod, cls = NODES[name].split(":")
    try:
        return getattr(importlib.import_module(mod), cls)
    except ModuleNotFoundError as e:
        if e.name and mod.startswith(e.name):
            raise UserError(f"service {name!r} is not built yet ({mod})") from None
        raise


def add_arguments(p) -> None:
    p.add_argument("name", help="service to run: " + ", ".join(NODES))
    p.add_argument("--rig", help="rig name (sets bus.rig)")
    p.add_argument("--connect", help="zenoh endpoint(s) of the router (sets bus.mode=client and bus.connect)")
    p.add_argument("--log-level", default="INFO")


def run(args, cfg) -> int:
    from services.common.runtime import run_live

    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format=f"%(asctime)s {args.name} %(levelname)s %(name)s: %(message)s")
    if args.rig:
        cfg.set("bus.rig", args.rig)
    if args.connect:
        cfg.set("bus.mode", "client")
        cfg.set("bus.connect", args.connect)
    cls = node_class(args.name)
    return run_live(cls, cfg)
