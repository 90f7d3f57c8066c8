"""Node runtime: periodic loop and heartbeat live, signed parameters, lockstep batch composition."""
import signal
import sys
import time

import pytest
import zenoh

from schemas.messages import Joints, ParamSet, Status
from services.common import auth
from services.common.bus import Bus, zenoh_config
from services.common.config import Config, Param, registry
from services.common.lockstep import LocalBus, run_batch
from services.common.runtime import Node
from tests.conftest import ROOT, Proc


@pytest.mark.integration
def test_live_node_rate_heartbeat_liveliness_and_clean_sigterm(router):
    statuses, joints, alive = [], [], []
    with Bus(zenoh.open(zenoh_config("client", connect=router)), "sim0", "t") as bus:
        bus.subscribe("status/acquisition", statuses.append)
        bus.subscribe("sensors/joints", joints.append)
        tok = bus.session.liveliness().declare_subscriber("swingsafe/sim0/alive/*", lambda s: alive.append(s.kind))
        node = Proc([sys.executable, "-m", "tests.common.runtime_nodes", router], cwd=ROOT)
        t_end = time.monotonic() + 30.0  # session start-up is slow on a loaded machine
        while len(statuses) < 3 and time.monotonic() < t_end:
            bus.poll(0.05)
        t0 = time.monotonic()
        rc = node.stop(signal.SIGTERM)
        stop_s = time.monotonic() - t0
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            bus.poll(0.05)
        tok.undeclare()
    assert rc == 0, node.output()
    assert stop_s < 3.0
    assert len(statuses) >= 3, "2 Hz heartbeat"
    st = statuses[-1]
    assert isinstance(st, Status) and st.service == "acquisition"
    # the heartbeat reports the achieved tick rate; its value depends on load, so only its sanity is checked
    assert 0 < st.rate_hz < 260, st.rate_hz
    ts = [j.t for j in joints]
    assert ts == sorted(ts) and len(ts) > 100
    assert all(abs(b - a - 1 / 200) < 1e-9 for a, b in zip(ts, ts[1:])), "drift-free: one tick per period, none lost"
    assert zenoh.SampleKind.PUT in alive and zenoh.SampleKind.DELETE in alive, "liveliness token declared then dropped"


class _Gain(Node):
    name = "testsvc"


@pytest.fixture
def tunable_key():
    reg = registry()
    reg["testsvc.gain"] = Param("testsvc.gain", 1.0, "-", "test gain", 0.0, 10.0, tunable=True)
    yield "testsvc.gain"
    del reg["testsvc.gain"]


def _node(secret=b"s3cret"):
    bus = LocalBus()
    n = _Gain(bus, Config(), verifier=auth.RequestVerifier(secret))
    acks = []
    bus.subscribe("params/testsvc", acks.append)
    n.start_params()
    bus.drain()
    return n, bus, acks


def test_signed_param_applied_and_acknowledged(tunable_key):
    n, bus, acks = _node()
    ack = n.handle_param_set(auth.make_request(tunable_key, 2.5, b"s3cret"))
    bus.drain()
    assert ack.ok and n.cfg[tunable_key] == 2.5
    assert acks[-1].values[tunable_key] == 2.5 and acks[-1].ack.ok


@pytest.mark.parametrize("case", ["unsigned", "wrong_secret", "stale", "replay", "out_of_range", "not_tunable"])
def test_unauthorised_or_invalid_param_changes_nothing(tunable_key, case):
    n, bus, acks = _node()
    good = auth.make_request(tunable_key, 3.0, b"s3cret")
    req = {
        "unsigned": ParamSet(request_id="x", key=tunable_key, value=3.0, issued_at=time.time()),
        "wrong_secret": auth.make_request(tunable_key, 3.0, b"guess"),
        "stale": auth.make_request(tunable_key, 3.0, b"s3cret", now=time.time() - 120),
        "replay": good,
        "out_of_range": auth.make_request(tunable_key, 99.0, b"s3cret"),
        "not_tunable": auth.make_request("leg.thigh_length_m", 0.4, b"s3cret"),
    }[case]
    if case == "replay":
        n.handle_param_set(good)
        n.cfg.set(tunable_key, 1.0)
    ack = n.handle_param_set(req)
    assert not ack.ok and ack.reason
    assert n.cfg[tunable_key] == 1.0 and n.cfg["leg.thigh_length_m"] == 0.43


def test_no_secret_refuses_everything(tunable_key):
    n, bus, acks = _node(secret=None)
    ack = n.handle_param_set(auth.make_request(tunable_key, 2.0, b"anything"))
    assert not ack.ok and "no lab secret" in ack.reason


class _Rig(Node):
    name = "acquisition"
    tick_hz = 1000.0

    def setup(self):
        self.pub = self.publisher("sensors/joints")
        self.k = 0

    def tick(self):
        self.k += 1
        self.pub.put(Joints(t=self.k * 1e-3, knee_deg=float(self.k), knee_vel_dps=0, ankle_deg=0, ankle_vel_dps=0))


class _Doubler(Node):
    name = "estimation"

    def setup(self):
        self.out = []
        self.subscribe("sensors/joints", lambda m: self.out.append(2 * m.knee_deg))


def test_lockstep_batch_is_synchronous_and_deterministic():
    seen = []
    nodes = run_batch([_Rig, _Doubler], Config(), until=lambda ns: ns[0].k >= 1500,
                      on_message=lambda k, m: seen.append(k))
    assert nodes[1].out == [2.0 * i for i in range(1, 1501)], "each step fully delivered before the next"
    assert seen.count("swingsafe/sim0/status/estimation") == 3, "heartbeats every 0.5 s of sim time"


# ---------------------------------------------------------------- tick() failures (run_live's guard)
class _Broken(Node):
    name = "acquisition"
    tick_hz = 100.0

    def setup(self):
        self.fail = True
        self.ticks = 0

    def tick(self):
        if self.fail:
            raise ValueError("sensor bus on fire")
        self.ticks += 1


def test_failing_tick_is_counted_shown_and_logged_rate_limited(caplog):
    from services.common import runtime

    n = _Broken(LocalBus(), Config())
    n.setup()
    guard = runtime._TickGuard(n)
    with caplog.at_level("WARNING", logger="swingsafe.acquisition"):
        for _ in range(50):
            guard()
    assert n.ticks == 0 and n.errors == 50 and n.tick_errors == 50
    st = n.status(100.0, 0.0)
    assert st.state == "degraded", "visible in the heartbeat"
    assert "ValueError: sensor bus on fire" in st.last_error and st.counters["handler_errors"] == 50
    failed = [r for r in caplog.records if "tick() failed" in r.getMessage()]
    assert len(failed) == 1 and failed[0].exc_info, "one report with its traceback, not 50"
    n.fail = False
    guard()
    assert n.ticks == 1 and n.state == "ok", "the next good tick clears the state the guard set"
    n.set_state("fallback", "the node's own state")
    n.fail = True
    guard()
    assert n.state == "degraded" and n.tick_errors == 51


@pytest.mark.integration
def test_live_node_survives_failing_ticks(router):
    """A tick() that raises does not stop the service: counted, shown as degraded, then ok again."""
    statuses, joints = [], []
    with Bus(zenoh.open(zenoh_config("client", connect=router)), "sim0", "t") as bus:
        bus.subscribe("status/acquisition", statuses.append)
        bus.subscribe("sensors/joints", joints.append)
        node = Proc([sys.executable, "-m", "tests.common.runtime_nodes", router, "flaky"], cwd=ROOT)
        deadline = time.monotonic() + 120.0           # generous: start-up is slow on a loaded machine
        while time.monotonic() < deadline and not (
                len(joints) > 50 and any(s.state == "ok" and s.counters.get("tick_errors") == 100 for s in statuses)):
            bus.poll(0.05)
        rc = node.stop(signal.SIGTERM)
        out = node.output()
    assert rc == 0, out
    bad = [s for s in statuses if s.state == "degraded"]
    assert bad, [(s.state, s.last_error) for s in statuses]
    assert "RuntimeError: boom" in bad[0].last_error and bad[0].counters["tick_errors"] >= 1
    good = [s for s in statuses if s.state == "ok" and s.counters.get("tick_errors") == 100]
    assert good, "it went on ticking and cleared its state"
    assert joints and joints[0].t == 1 / 200, "the first good tick published"
    assert out.count("tick() failed") == 1, out[-2000:]


# ---------------------------------------------------------------- run_live waits, it does not poll
class _CountingBus(Bus):
    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.polls = 0

    def poll(self, *a, **kw):
        self.polls += 1
        return super().poll(*a, **kw)


class _Slow(Node):
    name = "recorder"
    tick_hz = 5.0

    def setup(self):
        self.ticks = 0
        self.got = []
        self.subscribe("sensors/joints", self.got.append)

    def tick(self):
        self.ticks += 1


def test_run_live_sleeps_until_the_next_deadline_or_message():
    """A 5 Hz node wakes for its ticks, heartbeats and messages, not every 2 ms."""
    import threading

    from services.common.runtime import run_live

    made = {}

    def factory(cfg, name):
        conf = zenoh_config("peer", multicast=False)
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        made["bus"] = _CountingBus(zenoh.open(conf), "sim0", name)
        return made["bus"]

    made_node = {}

    class Node_(_Slow):
        def setup(self):
            super().setup()
            made_node["n"] = self

    stop = threading.Event()
    th = threading.Thread(target=run_live, args=(Node_, Config()), kwargs={"stop": stop, "bus_factory": factory})
    th.start()
    try:
        deadline = time.monotonic() + 60
        while "n" not in made_node and time.monotonic() < deadline:
            time.sleep(0.05)
        n, bus = made_node["n"], made["bus"]
        pub = bus.publisher("sensors/joints")
        t0, polls0, ticks0 = time.monotonic(), bus.polls, n.ticks
        for i in range(5):
            pub.put(Joints(t=float(i), knee_deg=0.0, knee_vel_dps=0.0, ankle_deg=0.0, ankle_vel_dps=0.0))
            time.sleep(0.3)
        wall = time.monotonic() - t0
        polls, ticks = bus.polls - polls0, n.ticks - ticks0
    finally:
        stop.set()
        th.join(30)
    assert not th.is_alive()
    assert [m.t for m in n.got] == [0.0, 1.0, 2.0, 3.0, 4.0], "messages are handled while it waits"
    # wake-ups: ticks (5 Hz), heartbeats (2 Hz), the 5 messages, the 4 Hz look at ``stop``; polling every
    # 2 ms would be ~750 in 1.5 s
    bound = 3 * (ticks + wall * (2 + 4) + 5) + 10
    assert polls <= bound, (polls, ticks, wall)
