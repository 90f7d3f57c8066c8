"""A service shell with no algorithm, for dashboard tuning tests: ``python -m tests.web.param_node ROUTER NAME``.

It runs the real runtime (:func:`services.common.runtime.run_live`): signed ``params/NAME/set``
requests are verified, validated against the registry and acknowledged on ``params/NAME``;
heartbeats on ``status/NAME``; a liveliness token.  NAME owns the registry's tunable keys of that
service (``estimation`` owns ``ekf.*``).
"""
import sys

from services.common.config import Config
from services.common.runtime import Node, run_live


def main() -> int:
    router, name = sys.argv[1], sys.argv[2]
    cls = type(f"{name.title()}Shell", (Node,), {"name": name, "tick_hz": 50.0})
    cfg = Config.load(None, ["bus.mode=client", f"bus.connect={router}"])
    return run_live(cls, cfg)


if __name__ == "__main__":
    sys.exit(main())
