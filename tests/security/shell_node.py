"""A service shell with no algorithm, on the lab router: ``python -m tests.security.shell_node NAME CLIENT.json5``.

The real runtime (:func:`services.common.runtime.run_live`): it verifies signed ``params/NAME/set``
requests with NAME's own key, validates them against the registry, applies and acknowledges them
on ``params/NAME`` and audits each one, like every service; it just has no algorithm to feed.
"""
import sys

from services.common.config import Config
from services.common.runtime import Node, run_live


def main() -> int:
    name, client = sys.argv[1], sys.argv[2]
    cls = type(f"{name.title()}Shell", (Node,), {"name": name, "tick_hz": 20.0})
    return run_live(cls, Config.load(None, ["bus.mode=client", f"bus.config_file={client}"]))


if __name__ == "__main__":
    sys.exit(main())
