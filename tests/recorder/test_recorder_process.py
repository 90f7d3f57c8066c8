"""The recorder as a real process over zenoh: SIGTERM gives a complete file with nothing lost;
SIGKILL leaves a file readable up to the documented loss bound, which ``recover`` completes."""
from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

from services.common import mcap_io
from services.recorder.check import lossless_report
from tests.recorder.live_helpers import start_loadgen, start_recorder
from tests.recorder.peers import TOPICS


def _counts(path):
    inf = mcap_io.info(path)
    return {k.split("/", 2)[2]: n for k, n in inf.counts.items()}, inf


@pytest.mark.integration
def test_sigterm_gives_a_complete_file_with_nothing_lost(router, tmp_path):
    out = tmp_path / "rec.mcap"
    rec, rec_out = start_recorder(router, out)
    gen, gen_out = start_loadgen(router, 3.0)
    try:
        done = gen_out.wait_json("done", timeout=60)["done"]
        time.sleep(1.5)   # two heartbeats: the final pub.* counters reach the recorder
        assert rec.stop(signal.SIGTERM, timeout=20) == 0, "".join(rec_out.all[-20:])
    finally:
        gen.stop()
        rec.stop()
    assert mcap_io.summary_ok(out)
    counts, inf = _counts(out)
    assert inf.complete
    for n in TOPICS:
        assert counts[n] == done[f"pub.{n}"] > 2000, n          # received = published, per topic
    md = mcap_io.read_metadata(out)
    pubc = json.loads(md["session_end"]["publisher_counters"])["status/acquisition"]
    for n in TOPICS:
        assert pubc[f"pub.{n}"] == counts[n]                    # and = the publisher's own status counters
    assert md["session"]["notes"] == "zero loss"
    rep = lossless_report(out)
    for n in TOPICS:
        assert rep[n] == {"published": counts[n], "recorded": counts[n], "lost": 0}


@pytest.mark.integration
@pytest.mark.fault
def test_sigkill_leaves_a_recoverable_file_within_the_loss_bound(router, tmp_path):
    max_loss = 1.0
    out = tmp_path / "rec.mcap"
    rec, rec_out = start_recorder(router, out, "--max-loss", str(max_loss))
    gen, gen_out = start_loadgen(router, 8.0)
    try:
        gen_out.wait_json("started_wall", timeout=60)
        time.sleep(3.0)
        kill_ns = time.time_ns()
        rec.stop(signal.SIGKILL)
    finally:
        gen.stop()
        rec.stop()
    assert not mcap_io.summary_ok(out)                          # cut short: no summary
    st = mcap_io.ReadStats()
    imu_t = [mm.t for _, tp, mm, _ in mcap_io.read_messages(out, topics=["sensors/imu"], stats=st)]
    assert len(imu_t) > 500 and str(out) in st.truncated
    assert np.allclose(np.diff(imu_t), 1e-3)                    # no gap up to the cut
    fixed = tmp_path / "fixed.mcap"
    inf = mcap_io.recover(out, fixed)
    assert inf.complete and mcap_io.summary_ok(fixed) and inf.counts["swingsafe/sim0/sensors/imu"] == len(imu_t)
    # the documented bound: max(max_loss_s, heartbeat period + 0.05 s); 1 s of slack for a loaded machine
    bound_s = max(max_loss, 0.55)
    lag_s = (kill_ns - inf.end_ns) / 1e9
    assert 0 <= lag_s <= bound_s + 1.0, lag_s
