"""The acquisition node in lockstep: topics at their rates, plan fallback, replay, and `simulate` to MCAP."""
from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from services.acquisition.node import RIG_TOPICS, AcquisitionNode
from services.acquisition.simulate_cmd import simulate
from services.common import mcap_io
from services.common.config import Config
from services.common.lockstep import run_batch


def _cfg(**kw):
    cfg = Config()
    cfg.update(kw)
    return cfg


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "r.mcap"
    cfg = _cfg(**{"rig.seed": 4, "rig.controller": "ab", "trip.enabled": True})
    summary = simulate(cfg, 2.0 / 60, out, progress=False)
    return out, summary, cfg


FULL_RATE = ("sensors/frame", "sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load", "truth/leg")


def test_simulate_writes_every_rig_topic_at_its_rate(recording):
    path, summary, _ = recording
    counts, times = Counter(), {}
    events = []
    for rig, topic, msg, lt in mcap_io.read_messages(path):
        counts[topic] += 1
        if topic in FULL_RATE:
            times.setdefault(topic, []).append(msg.t)
        if topic == "gait/events":
            events.append(msg.kind)
    n = round(summary["sim_s"] * 1000)
    # every sample at its rate, read back as the per-sample messages of contract v1 (and as frames)
    for topic in FULL_RATE:
        assert counts[topic] == n, topic
        assert np.allclose(np.diff(times[topic]), 1e-3), topic
    for topic in ("gait/events", "truth/trips"):
        assert counts[topic] == summary["published"][topic], topic      # lossless
    # on disk: the batches, about one per 10 ms (more: flushed before each gait event)
    on_disk = {k.split("/", 2)[2]: c for k, c in mcap_io.info(path).counts.items()}
    for topic in ("sensors/batch", "truth/batch"):
        assert on_disk[topic] == summary["published"][topic] >= n / 10, topic
    assert summary["published"]["sensors/frame"] == n
    assert {"toe_off", "heel_strike", "stance_anchor"} <= set(events)
    assert counts["plan/trajectory"] > 0 and counts["status/acquisition"] >= 4
    meta = mcap_io.read_metadata(path)
    assert meta["swingsafe.simulate"]["controller"] == "ab"


def test_simulate_is_deterministic_per_seed(recording, tmp_path):
    _, first, cfg = recording
    again = simulate(cfg, 2.0 / 60, tmp_path / "again.mcap", progress=False)
    keys = ("swings", "tripped_swings", "scuffs", "toe_strikes", "published", "plans", "fallbacks")
    assert {k: again[k] for k in keys} == {k: first[k] for k in keys}
    a = [m.knee_deg for _, _, m, _ in mcap_io.read_messages(recording[0], topics=["sensors/joints"])]
    b = [m.knee_deg for _, _, m, _ in mcap_io.read_messages(tmp_path / "again.mcap", topics=["sensors/joints"])]
    assert a == b


def _batch(cfg, seconds, classes=(AcquisitionNode,)):
    seen = []
    nodes = run_batch(list(classes), cfg, until=lambda ns: ns[0].sim.t >= seconds - 1e-9,
                      on_message=lambda k, m: seen.append((k, m)), heartbeats=True)
    return nodes, seen


def test_reactive_swing_without_planner_falls_back_to_minjerk_and_says_so():
    cfg = _cfg(**{"rig.seed": 2, "rig.controller": "reactive"})
    states = []
    nodes = run_batch([AcquisitionNode], cfg, until=lambda ns: ns[0].sim.t >= 1.4,
                      on_step=lambda ns: states.append((ns[0].state, ns[0].state_why)))
    node = nodes[0]
    assert node.n_fallbacks >= 1 and node.n_plans == 0
    why = [w for s, w in states if s == "fallback"]
    assert why and "no fresh plan" in why[0] and "minimum-jerk" in why[0]
    # The fallback still swings the knee (the baseline's 65° peak), it does not freeze.
    assert node.sim.counts["swings"] >= 1


def test_minjerk_with_planner_needs_no_fallback():
    from services.planning.node import PlanningNode

    cfg = _cfg(**{"rig.seed": 2, "rig.controller": "minjerk"})
    nodes, _ = _batch(cfg, 1.5, (AcquisitionNode, PlanningNode))
    assert nodes[0].n_plans > 10 and nodes[0].n_fallbacks == 0
    assert nodes[0].sim.limiter.n_commands > 300


def test_every_message_encodes_for_the_live_bus():
    """The live bus encodes with plain msgspec (no numpy hook): every field must be a plain type."""
    from services.common.bus import encode

    # A deep late drop on every swing, so trips (scuffs and toe strikes) are published too.
    cfg = _cfg(**{"rig.seed": 6, "trip.enabled": True, "rig.controller": "ab", "sensors.fault.nan_rate": 0.01,
                  "trip.depth_mean_m": 0.07, "trip.depth_sd_m": 0.0, "trip.onset_frac": [0.3, 0.3],
                  "trip.hold_frac": [1.0, 1.0]})
    kinds = Counter()

    def on(key, msg):
        encode(msg)
        kinds[key.split("/", 2)[2]] += 1

    order = []

    def on_ordered(key, msg):
        on(key, msg)
        order.append((key.split("/", 2)[2], msg))

    run_batch([AcquisitionNode], cfg, until=lambda ns: ns[0].sim.t >= 1.3, on_message=on_ordered)
    assert {"truth/batch", "sensors/batch", "gait/events", "truth/trips"} <= set(kinds)
    # every sample before an event reaches its consumers first: the batches are flushed up to its tick
    newest = {}
    for name, msg in order:
        if name in ("sensors/batch", "truth/batch"):
            newest[name] = msg.t
        elif name == "gait/events":
            assert newest["sensors/batch"] >= msg.t - 1e-9 and newest["truth/batch"] >= msg.t - 1e-9, msg


def test_replay_source_republishes_the_recording(recording):
    path, summary, _ = recording
    cfg = _cfg(**{"acquisition.source": "replay", "acquisition.replay_file": str(path)})
    out = Counter()

    def on(k, m):
        out[k.split("/", 2)[2]] += 1

    nodes = run_batch([AcquisitionNode], cfg, until=lambda ns: ns[0].state == "done", on_message=on,
                      heartbeats=False)
    for topic in RIG_TOPICS:
        assert out[topic] == summary["published"][topic], topic


def test_live_tuning_reaches_the_rig_and_the_elicitation():
    from services.common.lockstep import LocalBus, build_nodes

    node = build_nodes([AcquisitionNode], _cfg(**{"trip.enabled": True}), LocalBus())[0]
    try:
        node.cfg.set("rig.knee_kp", 450.0)
        node.cfg.set("trip.depth_mean_m", 0.01)
        node.cfg.set("acquisition.plan_stale_ms", 50.0)
        node.on_params({"rig.knee_kp": 450.0, "trip.depth_mean_m": 0.01, "acquisition.plan_stale_ms": 50.0})
        assert node.sim.p.knee_kp == 450.0
        assert node.sim.elicitation.p.depth_mean_m == 0.01
        assert node.stale_s == pytest.approx(0.05)
    finally:
        node.close()
