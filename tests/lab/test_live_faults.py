"""Faults against one live lab (`swingsafe up`, every built service, reactive swings, recording on).

The tests share the lab and run in this order (each leaves it running for the next):

1. **fuzz**: 10,000 hypothesis payloads, each made so that it does NOT decode as its topic's
   type, onto every topic, one topic at a time; after each topic every service's drop counter
   must have grown by a whole multiple (0, 1, 2 subscriptions) of what was sent there.
   No service may crash or restart.
2. **estimator kill**: SIGKILL the estimator in mid-swing. No plan uses a pose older than
   20 ms of rig time: from then on every plan is a flagged fallback (stale pose, minimum jerk
   from the measured joints); no plan coefficient and no measured joint is NaN or out of
   range; the supervisor restarts the estimator and reactive planning resumes at a later swing.
3. **router kill**: SIGKILL the router; the supervisor restarts it; every service rejoins by
   itself (same process) within 5 s of the router being back; the recording holds the gap
   and the supervisor's note of the crash.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import time

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas import topics
from services.common import mcap_io
from services.lab.supervisor import descendants
from tests.lab.lablive import LiveLab, built_services
from tests.lab.observer import Observer

pytestmark = [pytest.mark.fault, pytest.mark.integration]

TOTAL = 10_000
BATCH = 10
GOOD = ("ok", "soft", "reused")
FALLBACK = ("stale_pose", "fallback_minjerk")
MINJERK = FALLBACK + ("minjerk",)     # "minjerk": the baseline the planner publishes at each toe-off


# kept shallow on purpose: hypothesis draws ~400 payloads/s here, and the structure that matters
# is "the right field names with the wrong values", not deep nesting
_leaf = st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8)
_json = _leaf | st.lists(_leaf, max_size=4) | st.dictionaries(st.text(max_size=6), _leaf, max_size=3)


def _dumps(v) -> bytes:
    return json.dumps(v, allow_nan=True).encode()


def payloads_for(tp: type):
    fields = list(getattr(tp, "__struct_fields__", ()))
    struct_like = st.dictionaries(st.sampled_from(fields), _json, max_size=8) if fields else _json
    dec = msgspec.json.Decoder(tp)

    def bad(b: bytes) -> bool:
        try:
            dec.decode(b)
        except (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError):
            return True
        return False

    return st.one_of(st.binary(max_size=96), _json.map(_dumps), struct_like.map(_dumps),
                     struct_like.map(lambda d: _dumps(d)[: max(1, len(_dumps(d)) // 2)])).filter(bad)


def fuzz_topics() -> list[str]:
    names = list(topics.TOPICS)
    names += [f"params/{s}/set" for s in topics.SERVICES]
    return names


def _settled_drops(lab: LiveLab, names: list[str], timeout_s: float = 30.0) -> dict[str, int]:
    """Drop counters once two fresh heartbeats of every service agree."""
    deadline = time.monotonic() + timeout_s
    prev = None
    while time.monotonic() < deadline:
        n0 = {n: lab.status_n.get(n, 0) for n in names}
        cur = {}
        for n in names:
            # a service behind on its 1 kHz input beats late (the heartbeat waits for the backlog)
            hb = lab.heartbeat_after(n, n0[n], timeout_s=15.0)
            assert hb is not None, f"{n} stopped beating:\n{lab.log(n)}"
            cur[n] = int(hb["drops"]) if hb.get("drops") is not None else 0
        if cur == prev:
            return cur
        prev = cur
    raise AssertionError(f"drop counters did not settle: {prev}")


@pytest.fixture(scope="module")
def live(tmp_path_factory, default_gp):
    names = built_services()
    assert {"acquisition", "estimation", "prediction", "planning", "recorder"} <= set(names), names
    tmp = tmp_path_factory.mktemp("live")
    rec = tmp / "rec" / "faults.mcap"
    lab = LiveLab(tmp, names, sets=["runtime.heartbeat_hz=10", "lab.status_hz=5", "rig.controller=reactive",
                                    "lab.backoff_initial_s=1.0", f"lab.gp_model={default_gp['model']}",
                                    "recorder.autostart=true", f"recorder.out={rec}"])
    obs = Observer()
    try:
        lab.connect()
        obs.attach(lab.session)
        assert lab.wait_heartbeats(names + ["lab"], 90), "".join(lab.lines)
        lab.obs = obs
        lab.rec = rec
        yield lab
    finally:
        obs.detach()
        lab.close()


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_ten_thousand_fuzzed_payloads_crash_nothing_and_drops_match(live):
    lab = live
    names = lab.services
    pids = {n: lab.status[n].get("pid") for n in names}
    per_topic = TOTAL // len(fuzz_topics())
    sent: dict[str, int] = {}
    deltas: dict[str, dict[str, int]] = {}
    before = _settled_drops(lab, names)
    for name in fuzz_topics():
        tp = topics.type_for(name)
        key = topics.key("sim0", name)
        pub = lab.session.declare_publisher(key)
        count = [0]

        @settings(max_examples=max(1, per_topic // BATCH), deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(st.lists(payloads_for(tp), min_size=BATCH, max_size=BATCH))
        def send(batch):
            for b in batch:
                pub.put(b)
                count[0] += 1

        send()
        pub.undeclare()
        sent[name] = count[0]
        after = _settled_drops(lab, names)
        deltas[name] = {n: after[n] - before[n] for n in names}
        before = after
    assert sum(sent.values()) >= 0.95 * TOTAL, sent
    for name, d in deltas.items():
        for svc, delta in d.items():
            assert delta in (0, sent[name], 2 * sent[name]), (
                f"{svc} counted {delta} drops for {sent[name]} bad payloads on {name}")
    # the subscribers we know must have counted them
    expect = {"planning": ["estimate/batch", "sensors/batch"], "estimation": ["sensors/batch"],
              "prediction": ["estimate/batch"], "dashboard": ["estimate/batch", "truth/batch"]}
    for svc, tops in expect.items():
        if svc in names:
            for t in tops:
                assert deltas[t][svc] >= sent[t], f"{svc} did not count the bad payloads on {t}"
    # every param service counted the bad requests sent to it
    for svc in names:
        if svc in ("planning", "estimation", "prediction", "acquisition"):
            assert deltas[f"params/{svc}/set"][svc] >= sent[f"params/{svc}/set"]
    # nothing crashed or restarted
    lab_status = lab.heartbeat_after("lab", lab.status_n["lab"], 5.0)
    assert lab_status is not None
    for n in names:
        assert lab_status["counters"][f"restarts.{n}"] == 0, (n, lab.log(n))
        assert lab_status["counters"][f"alive.{n}"] == 1
        assert lab.status[n].get("pid") == pids[n]


def test_kill_the_estimator_mid_swing(live):
    lab, obs = live, live.obs
    with obs.lock:              # forget what the fuzz test put on the topics
        obs.plans.clear()
        obs.joints_bad.clear()
        obs.joints_n = 0
    # mid-swing of a reactive swing that is being planned normally
    deadline = time.monotonic() + 60
    target = None
    while time.monotonic() < deadline and target is None:
        with obs.lock:
            plans = list(obs.plans[-30:])
        sw = [p for p in plans if p["status"] in GOOD]
        if len(sw) >= 6 and len({p["swing"] for p in sw[-6:]}) == 1:
            target = sw[-1]
        time.sleep(0.005)
    assert target is not None, f"no reactive swing planned normally: {[p['status'] for p in obs.plans[-20:]]}"
    pid = lab.status["estimation"]["pid"]
    os.kill(pid, signal.SIGKILL)
    w_kill = time.time()
    time.sleep(0.5)
    with obs.lock:
        last_pose_t = max(t for t, w in obs.est_t if w <= w_kill + 0.05)
    # the swing in which it died, and the next ones until the estimator is back
    back = lab.heartbeat_after("estimation", lab.status_n.get("estimation", 0), timeout_s=45)
    assert back is not None and back["pid"] != pid, (
        f"the supervisor did not restart the estimator: {lab.log('estimation')}")
    with obs.lock:
        est_back_t = min((t for t, w in obs.est_t if w > w_kill + 0.3), default=float("inf"))
    # reactive resumes at a later swing
    deadline = time.monotonic() + 30
    resumed = None
    while time.monotonic() < deadline and resumed is None:
        with obs.lock:
            resumed = next((p for p in obs.plans if p["t"] > est_back_t and p["status"] in GOOD
                            and p["swing"] > target["swing"]), None)
        time.sleep(0.05)
    with obs.lock:
        plans = list(obs.plans)
        joints_bad = list(obs.joints_bad)
        joints_n = obs.joints_n
    lab_st = lab.heartbeat_after("lab", lab.status_n.get("lab", 0), 5.0)
    after = [p for p in plans if last_pose_t + 0.020 < p["t"] < est_back_t and p["ctl"] == "reactive"]
    assert after, "no reactive-swing plan while the estimator was down"
    first = min(after, key=lambda p: p["t"])
    # the planner runs every 10 ms of rig time: its first cycle past 20 ms is at most 30 ms after the
    # last pose, one more if a cycle slipped under load (never later: no plan may wait for poses)
    assert first["t"] - last_pose_t <= 0.020 + 0.0205, "the first plan after the stale limit came late"
    good_while_down = [p for p in after if p["status"] in GOOD]
    assert not good_while_down, f"planned on stale poses: {good_while_down[:3]}"
    assert first["status"] in FALLBACK, first
    assert all(p["status"] in MINJERK for p in after), {p["status"] for p in after}
    assert all(p["finite"] for p in plans), "a plan with non-finite coefficients"
    assert joints_n > 1000 and not joints_bad, joints_bad[:3]
    assert lab_st is not None and lab_st["counters"]["restarts.estimation"] >= 1
    assert resumed is not None, "reactive planning did not resume after the estimator came back"
    print(f"estimator killed at rig t={last_pose_t:.3f} (swing {target['swing']}); first fallback plan "
          f"{1e3 * (first['t'] - last_pose_t):.1f} ms of rig time after the last pose, status {first['status']}; "
          f"{len(after)} fallback plans; reactive again at swing {resumed['swing']}")


def test_router_killed_and_restarted_every_service_rejoins_within_5s(live):
    """Runs last: it stops the shared lab to read the finalised recording."""
    lab, names, rec = live, live.services, live.rec
    assert "recorder" in names
    try:
        assert lab.wait_heartbeats(names + ["lab"], 30), "".join(lab.lines)
        before = lab.heartbeat_after("lab", lab.status_n.get("lab", 0), 5.0)["counters"]
        pids = {n: lab.status[n]["pid"] for n in names}
        router = [p for p in descendants(lab.proc.pid) if "services.lab.router" in _cmdline(p)]
        assert len(router) == 1
        time.sleep(1.0)
        t_kill = time.monotonic()
        os.kill(router[0], signal.SIGKILL)
        deadline = t_kill + 3
        while time.monotonic() < deadline and _listening(lab.router_port):
            time.sleep(0.01)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not _listening(lab.router_port):
            time.sleep(0.01)
        t_up = time.monotonic()
        assert _listening(lab.router_port), "the supervisor did not bring the router back"
        n_up = dict(lab.status_n)
        rejoin: dict[str, float] = {}
        for n in names:
            hb = lab.heartbeat_after(n, n_up.get(n, 0), timeout_s=8.0)
            if hb is not None:
                rejoin[n] = time.monotonic() - t_up
        assert set(rejoin) == set(names), f"never rejoined: {set(names) - set(rejoin)}"
        slow = {n: round(s, 2) for n, s in rejoin.items() if s > 5.0}
        assert not slow, f"rejoined later than 5 s after the router came back: {slow}"
        for n in names:
            assert lab.status[n]["pid"] == pids[n], f"{n} was restarted instead of reconnecting"
        lab_st = lab.heartbeat_after("lab", lab.status_n.get("lab", 0), 5.0)
        assert lab_st is not None
        assert lab_st["counters"]["restarts.router"] == before["restarts.router"] + 1
        assert all(lab_st["counters"][f"restarts.{n}"] == before[f"restarts.{n}"] for n in names)
        outage = t_up - t_kill
        print(f"router outage {outage:.2f} s; rejoin after router back: "
              + ", ".join(f"{n} {s:.2f} s" for n, s in sorted(rejoin.items())))
    finally:
        live.obs.detach()
        rc = lab.close()
    assert rc == 0
    # the recording: the supervisor's note of the crash, and the gap in every heartbeat stream
    assert rec.exists(), lab.log("recorder")
    notes, beats = [], []
    for _rig, topic, msg, lt in mcap_io.read_messages(rec, topics=["status/lab", "status/planning"], decode=False):
        if topic == "status/lab":
            notes.append(msg)
        else:
            beats.append(lt)
    assert any(b"router (pid" in m and b"SIGKILL" in m for m in notes), "no note of the router crash recorded"
    gaps = [(b - a) / 1e9 for a, b in zip(beats, beats[1:])]
    assert gaps and max(gaps) >= 0.5 * outage, (max(gaps) if gaps else None, outage)
