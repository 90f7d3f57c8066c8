"""A small node for runtime tests: ticks at 200 Hz and echoes joints on the estimate topic's rate counter."""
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


if __name__ == "__main__":
    cfg = Config.load(None, ["bus.mode=client", f"bus.connect={sys.argv[1]}"])
    sys.exit(run_live(TickerNode, cfg))
