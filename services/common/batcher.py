"""Sends a 1 kHz stream as batch messages at 100 Hz (schemas/topics.py ``BATCH_SAMPLES``).

A batch goes out when its newest sample falls on the 10 ms grid of rig time, so batches of
every stream cover the same ticks whatever the service's start; also when it is full (a
stream off the 1 ms grid) and when the caller flushes (a gait event: the samples before an
event reach every consumer before the event does).
"""
from __future__ import annotations

from typing import Any, Callable

from schemas.topics import BATCH_SAMPLES


class Batcher:
    def __init__(self, publisher, make: Callable[[float, list], Any], samples: int = BATCH_SAMPLES):
        """``make(t_newest, samples) -> message``; ``publisher.put(message)`` sends it."""
        self.pub = publisher
        self.make = make
        self.samples = samples
        self.items: list = []
        self.sent = 0                  # batches

    def add(self, sample) -> bool:
        """Queue one sample (with ``.t`` in s); True if a batch went out."""
        self.items.append(sample)
        if round(sample.t * 1000.0) % self.samples == 0 or len(self.items) >= self.samples:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        if self.items:
            items, self.items = self.items, []
            self.pub.put(self.make(items[-1].t, items))
            self.sent += 1
