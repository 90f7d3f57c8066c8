"""The bus over real zenoh sessions in separate processes, through the embedded router."""
import sys
import time

import pytest
import zenoh

from schemas import topics
from services.common.bus import Bus, zenoh_config
from tests.conftest import ROOT, Proc

pytestmark = pytest.mark.integration


def client_bus(endpoint: str) -> Bus:
    return Bus(zenoh.open(zenoh_config("client", connect=endpoint)), "sim0", "test")


def test_10k_messages_between_processes_none_lost(router):
    got = []
    with client_bus(router) as bus:
        bus.subscribe("sensors/joints", lambda m: got.append(m.knee_deg))
        pub = Proc([sys.executable, "-m", "tests.common.bus_peers", "publish", router, "10000"], cwd=ROOT)
        deadline = time.monotonic() + 60
        while len(got) < 10000 and time.monotonic() < deadline:
            bus.poll(0.1)
        assert pub.p.wait(30) == 0, pub.output()
        bus.poll(0.2)
    assert len(got) == 10000
    assert got == [float(i) for i in range(10000)], "reliable, in order"


def test_garbage_on_every_topic_is_counted_and_dropped(router):
    names = list(topics.TOPICS)
    per_topic = 12
    valid = []
    with client_bus(router) as bus:
        for name in names:
            bus.subscribe(name, (lambda m: valid.append(m)) if name == "sensors/joints" else (lambda m: None))
        time.sleep(0.3)
        g = Proc([sys.executable, "-m", "tests.common.bus_peers", "garbage", router, ",".join(names), str(per_topic)],
                 cwd=ROOT)
        deadline = time.monotonic() + 20
        while (bus.drops.total < per_topic * len(names) or not valid) and time.monotonic() < deadline:
            bus.poll(0.1)
        assert g.p.wait(20) == 0, g.output()
        for name in names:
            assert bus.drops.counts[bus.key(name)] == per_topic, name
        assert len(valid) == 1 and valid[0].t == 1.0, "the subscriber is still alive and decoding"
