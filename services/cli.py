"""``swingsafe``: the command-line contract v1 (ARCHITECTURE.md).

Each command lives in its owner's module, which provides ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args, cfg) -> int``.  This file only
dispatches.  User errors raise :class:`UserError` (or ConfigError) and exit 2
with a one-line message, never a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from services.common.config import Config, ConfigError
from services.common.errors import UserError

# command → module implementing it (in the order ``--help`` lists them)
COMMANDS: dict[str, str] = {
    "up": "services.lab.up_cmd",
    "status": "services.lab.status_cmd",
    "stop": "services.lab.stop_cmd",
    "simulate": "services.acquisition.simulate_cmd",
    "gait": "services.acquisition.gait_cmd",
    "train-gp": "services.prediction.train_cmd",
    "eval-gp": "services.prediction.eval_cmd",
    "analyze": "services.analysis.analyze_cmd",
    "experiment": "services.analysis.experiment_cmd",
    "bench": "bench.bench_cmd",
    "record": "services.recorder.record_cmd",
    "replay": "services.recorder.replay_cmd",
    "recover": "services.recorder.recover_cmd",
    "tune-ekf": "services.estimation.tune_cmd",
    "config": "services.common.config_cmd",
    "calibrate": "services.acquisition.osl.calibrate_cmd",
    "mocap": "services.acquisition.osl.mocap",
    "service": "services.common.service_cmd",
    "users": "web.users_cmd",
    "audit": "services.common.audit_cmd",
}

FALLBACK_HELP = {
    "up": "run the live lab: embedded router, every service, the dashboard",
    "status": "show the running lab (services, pids, rates, heartbeats, recorder file, URL)",
    "stop": "stop the running lab cleanly",
    "simulate": "batch closed-loop session to MCAP",
    "gait": "check a user-gait CSV (gait check CSV): statistics, fitted rig, clean baseline walk",
    "train-gp": "train the swing-phase hip predictor on recorded swings",
    "eval-gp": "forecast accuracy of a GP model on recordings",
    "analyze": "outcome metrics of recordings",
    "experiment": "the paper's protocol end to end",
    "bench": "per-stage timings",
    "record": "record the live topics to MCAP",
    "replay": "publish a recording onto the bus",
    "recover": "rebuild the summary of a recording cut short",
    "tune-ekf": "fit the EKF parameters against truth",
    "config": "print the configuration (--defaults: every parameter as TOML)",
    "calibrate": "calibrate an Open Source Leg from a standing trial",
    "mocap": "add motion capture to a leg's recording as truth/leg (for tune-ekf)",
    "service": "run one service as a process (used by `up` and the containers)",
    "users": "clinician accounts of the dashboard: add, list, revoke, role",
    "audit": "print or filter the audit log",
}


OWN_PACKAGES = ("services", "web", "schemas", "bench")


class Unavailable:
    """A command whose third-party dependency this environment lacks (the leg's .venv-osl has no
    pybullet, viser, piqp...): listed, and refused with the package's name when run."""

    def __init__(self, name: str, package: str):
        self.name, self.package = name, package
        self.HELP = f"{FALLBACK_HELP[name]} (not in this environment: needs {package!r})"

    def add_arguments(self, p) -> None:
        p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

    def run(self, args, cfg) -> int:
        raise UserError(f"not available in this environment: it needs the Python package {self.package!r} "
                        f"(the main environment, `make venv`)")


def _load(name: str):
    try:
        return importlib.import_module(COMMANDS[name])
    except ModuleNotFoundError as e:
        if e.name and COMMANDS[name].startswith(e.name):
            return None
        top = (e.name or "").split(".", 1)[0]
        if top and top not in OWN_PACKAGES:
            return Unavailable(name, top)
        raise


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line and exit 2, like every other user error (not argparse's usage block)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see `{self.prog} --help`)\n")


def build_parser() -> tuple[argparse.ArgumentParser, dict]:
    parser = _Parser(prog="swingsafe", description="SwingSafe: reactive trip avoidance lab.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    mods = {}
    for name in COMMANDS:
        mod = _load(name)
        mods[name] = mod
        help_ = getattr(mod, "HELP", None) or FALLBACK_HELP[name] + ("" if mod else " (not built yet)")
        p = sub.add_parser(name, help=help_, description=help_)
        p.add_argument("--config", metavar="FILE", help="TOML configuration file")
        p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="sets",
                       help="override one configuration key (repeatable)")
        if mod is not None:
            mod.add_arguments(p)
        else:
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser, mods


def main(argv: list[str] | None = None) -> int:
    parser, mods = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    mod = mods[args.command]
    if mod is None:
        print(f"swingsafe {args.command}: not built yet ({FALLBACK_HELP[args.command]})", file=sys.stderr)
        return 2
    try:
        cfg = Config.load(args.config, args.sets)
        return int(mod.run(args, cfg) or 0)
    except (UserError, ConfigError) as e:
        print(f"swingsafe {args.command}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # output piped into e.g. `head`: not an error of ours; silence the flush at exit too
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
