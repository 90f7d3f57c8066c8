"""MCAP recordings of SwingSafe sessions (recordings/README.md): the names the rest of the code imports.

Writing is :mod:`services.common.mcap_write` (``McapWriter``, on ``mcap.writer.Writer``); reading is
:mod:`services.common.mcap_read` (``read_messages``, ``read_metadata``, ``info``, ``recover``,
``summary_ok``, ``iter_records``, ``diagnose``, on ``mcap.reader`` and ``mcap.stream_reader``).  This
module re-exports them so ``from services.common import mcap_io`` keeps working.
"""
from __future__ import annotations

import time  # noqa: F401  (tests patch mcap_io.time.monotonic: the writer's flush clock)

from services.common.codec import ENCODER as _ENCODER  # noqa: F401  (one encoder for wire and file)
from services.common.mcap_read import (FileInfo, ReadStats, diagnose, info, iter_records, read_messages,
                                       read_metadata, recover, rewrite, summary_ok)
from services.common.mcap_write import PROFILE, FoxgloveViews, McapWriter, schema_type, topic_type

__all__ = ["McapWriter", "FoxgloveViews", "ReadStats", "FileInfo", "read_messages", "read_metadata", "iter_records",
           "info", "recover", "rewrite", "summary_ok", "topic_type", "schema_type", "diagnose", "PROFILE"]
