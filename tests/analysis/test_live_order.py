"""A live recording logs each batch when it arrives (wall clock): its samples can reach a reader a
little out of rig-time order.  The analysis and the offline EKF must read it as if it were in order."""
from __future__ import annotations

import random

from services.analysis.session import Session
from services.common.config import Config
from services.estimation import offline
from services.estimation.synthetic import make_walk
from tests.estimation.test_node_offline import sensor_messages, truth_messages


def _jittered(items, seed=3, span=12):
    """Blocks of ``span`` messages, each block's place swapped with the next now and then (a late batch)."""
    rnd = random.Random(seed)
    blocks = [items[i:i + span] for i in range(0, len(items), span)]
    for i in range(len(blocks) - 1):
        if rnd.random() < 0.3:
            blocks[i], blocks[i + 1] = blocks[i + 1], blocks[i]
    return [x for b in blocks for x in b]


def test_session_tables_are_in_rig_time_order_whatever_the_log_order():
    w = make_walk(1, seed=5)
    truth = truth_messages(w)
    rows = [("sim0", "truth/leg", m, 0) for m in truth]
    a = Session.from_messages(rows)
    b = Session.from_messages(_jittered(rows))
    assert (b.truth.data == a.truth.data).all()
    assert list(b.truth["t"]) == sorted(m.t for m in truth) == list(a.truth["t"])


def test_offline_reestimate_and_its_errors_are_the_same_for_a_jittered_log():
    w = make_walk(1, seed=5)
    msgs = sensor_messages(w, stop=800)
    ref = offline.reestimate([("sim0", "x", m, 0) for m in msgs], Config())
    got = offline.reestimate([("sim0", "x", m, 0) for m in _jittered(msgs, span=40)], Config())
    assert got == ref and len(ref) == 800
    truth = [m for m in truth_messages(w) if m.t <= ref[-1].t]
    e_ref = offline.heel_toe_rmse_mm(ref, truth)
    assert offline.heel_toe_rmse_mm(ref, _jittered(truth, span=10)) == e_ref and e_ref < 30
