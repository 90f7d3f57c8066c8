"""A 30 s live recording at full rate (6 topics × 1 kHz, 180 000 messages) with zero messages lost, per topic.

Real processes over a zenoh router: the publisher runs on the node runtime and reports its own
``pub.<topic>`` counters on ``status/acquisition``; the recorder is ``swingsafe record``.  Runs ~35 s
(it ran 60 s until the suite needed the time: a loss shows in the first 30 s as well);
``SWINGSAFE_LIVE_S`` sets the length.
"""
from __future__ import annotations

import json
import os
import signal
import time

import pytest

from services.common import mcap_io
from services.recorder.check import lossless_report
from tests.recorder.live_helpers import start_loadgen, start_recorder
from tests.recorder.peers import TOPICS

SECONDS = float(os.environ.get("SWINGSAFE_LIVE_S", "30"))


@pytest.mark.integration
@pytest.mark.timeout(int(SECONDS * 3 + 120))
def test_live_full_rate_zero_loss(router, tmp_path):
    out = tmp_path / "live.mcap"
    rec, rec_out = start_recorder(router, out)
    gen, gen_out = start_loadgen(router, SECONDS)
    try:
        gen_out.wait_json("started_wall", timeout=60)
        done = gen_out.wait_json("done", timeout=SECONDS * 3 + 30)["done"]
        time.sleep(1.5)
        assert rec.stop(signal.SIGTERM, timeout=30) == 0, "".join(rec_out.all[-20:])
    finally:
        gen.stop()
        rec.stop()
    inf = mcap_io.info(out)
    assert inf.complete and mcap_io.summary_ok(out)
    counts = {k.split("/", 2)[2]: n for k, n in inf.counts.items()}
    pubc = json.loads(mcap_io.read_metadata(out)["session_end"]["publisher_counters"])["status/acquisition"]
    for n in TOPICS:
        assert done[f"pub.{n}"] >= SECONDS * 1000 * 0.5, "publisher fell far behind its rate"
        assert counts[n] == done[f"pub.{n}"] == pubc[f"pub.{n}"], n
    rep = lossless_report(out)
    assert all(rep[n]["lost"] == 0 and rep[n]["recorded"] == rep[n]["published"] for n in TOPICS)
