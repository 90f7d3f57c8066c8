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


def test_one_publishers_topics_arrive_in_the_order_they_were_published(router):
    """The rig's four sensor topics reach poll() interleaved as they were put: a busy subscriber does
    not see them reordered (callbacks run on the thread that reads the link, not one thread per topic)."""
    n = 3000
    seen: list[tuple[float, str]] = []
    names = ("sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load")
    with client_bus(router) as bus:
        for name in names:
            bus.subscribe(name, lambda m, _n=name: seen.append((m.t, _n)))
        pub = Proc([sys.executable, "-m", "tests.common.bus_peers", "interleaved", router, str(n)], cwd=ROOT)
        deadline = time.monotonic() + 120
        while len(seen) < 4 * n and time.monotonic() < deadline:
            bus.poll(0.05)
            x = 0
            for i in range(20_000):        # a busy service: the GIL is mostly held here
                x += i
        assert pub.p.wait(60) == 0, pub.output()
        bus.poll(0.5)
    assert len(seen) == 4 * n
    expected = [(round(i * 1e-3, 9), name) for i in range(n) for name in names]
    assert [(round(t, 9), name) for t, name in seen] == expected


def test_poll_stops_at_its_deadline_and_wake_returns_at_once():
    conf = zenoh_config("peer")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    got = []
    with Bus(zenoh.open(conf), "sim0", "t") as bus:
        bus.subscribe("sensors/joints", got.append)
        pub = bus.publisher("sensors/joints")
        from schemas.messages import Joints
        for i in range(5):
            pub.put(Joints(t=float(i), knee_deg=0.0, knee_vel_dps=0.0, ankle_deg=0.0, ankle_vel_dps=0.0))
        deadline = time.monotonic() + 30
        while bus.backlog() < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert bus.poll(0, until=time.monotonic()) == 1, "a deadline already passed: one message, the rest wait"
        assert bus.backlog() == 4
        assert bus.poll(0) == 4 and [m.t for m in got] == [0.0, 1.0, 2.0, 3.0, 4.0]
        bus.wake()
        t0 = time.monotonic()
        assert bus.poll(60.0) == 0, "a wake-up is no message"
        assert time.monotonic() - t0 < 30.0, "and it ended the wait"
