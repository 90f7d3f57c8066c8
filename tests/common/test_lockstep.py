"""Lockstep batch mode: the per-step message batch (``on_messages``) that `simulate` records from."""
from schemas.messages import Joints
from services.common.config import Config
from services.common.lockstep import LocalBus, run_batch
from services.common.runtime import Node


class _Rig(Node):
    name = "acquisition"
    tick_hz = 1000.0

    def setup(self):
        self.pub = self.publisher("sensors/joints")
        self.k = 0

    def tick(self):
        self.k += 1
        self.pub.put(Joints(t=self.k * 1e-3, knee_deg=float(self.k), knee_vel_dps=0, ankle_deg=0, ankle_vel_dps=0))


class _Echo(Node):
    name = "estimation"

    def setup(self):
        self.pub = self.publisher("sensors/load")
        self.subscribe("sensors/joints", lambda m: self.pub.put({"t": m.t, "echo": m.knee_deg}))


def test_on_messages_gets_each_step_in_delivery_order():
    one, steps = [], []
    run_batch([_Rig, _Echo], Config(), until=lambda ns: ns[0].k >= 600, on_message=lambda k, m: one.append((k, m)),
              on_messages=lambda nodes, items: steps.append((nodes[0].k, list(items))))
    assert [item for _, items in steps for item in items] == one, "the same messages, in the same order"
    assert [k for k, _ in steps] == list(range(1, 601)), "one call per step"
    k, items = steps[9]
    assert [key.rsplit("/", 1)[1] for key, _ in items] == ["joints", "load"], "a reply is delivered in its step"
    assert items[1][1] == {"t": 0.01, "echo": 10.0}
    k, items = steps[499]   # 0.5 s: the heartbeats are in that step's batch
    assert {key for key, _ in items} >= {"swingsafe/sim0/status/acquisition", "swingsafe/sim0/status/estimation"}


def test_tap_collects_what_drain_delivers():
    bus = LocalBus()
    got = []
    bus.subscribe("sensors/joints", got.append)
    bus.tap = tapped = []
    bus.publisher("sensors/joints").put(1)
    bus.publisher("sensors/imu").put(2)
    assert bus.drain() == 2
    assert got == [1] and tapped == [("swingsafe/sim0/sensors/joints", 1), ("swingsafe/sim0/sensors/imu", 2)]
