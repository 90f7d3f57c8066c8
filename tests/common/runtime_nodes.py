"""Small nodes for runtime tests, run as services: ``python -m tests.common.runtime_nodes ROUTER [flaky]``.

* ``TickerNode``: ticks at 200 Hz, publishing ``sensors/joints`` with t = tick / 200 Hz;
* ``FlakyTickerNode`` (``flaky``): the same, but its first ``FAILING`` ticks raise.
"""
import sys

from schemas.messages import Joints
from services.common.config import Config
from services.common.runtime import Node, run_live


class TickerNode(Node):
    name = "acquisition"
    tick_hz = 200.0

    def setup(self):
        self.pub = self.publisher("sensors/joints")
        self.n = 0

    def tick(self):
        self.n += 1
        self.last_t = self.n / self.tick_hz
        self.pub.put(Joints(t=self.last_t, knee_deg=0.0, knee_vel_dps=0.0, ankle_deg=0.0, ankle_vel_dps=0.0))

    def counters(self):
        return {"pub.sensors/joints": self.n}


class FlakyTickerNode(TickerNode):
    FAILING = 100

    def setup(self):
        super().setup()
        self.calls = 0

    def tick(self):
        self.calls += 1
        if self.calls <= self.FAILING:
            raise RuntimeError(f"boom {self.calls}")
        super().tick()


if __name__ == "__main__":
    flaky = sys.argv[2:] == ["flaky"]
    cfg = Config.load(None, ["bus.mode=client", f"bus.connect={sys.argv[1]}"]
                      + (["runtime.heartbeat_hz=10"] if flaky else []))
    sys.exit(run_live(FlakyTickerNode if flaky else TickerNode, cfg))
