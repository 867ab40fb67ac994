"""The frames as they reach the tracker: as fast as it takes them, or replayed at the sequence's rate.

In real-time replay frame ``i`` arrives ``timestamps[i] - timestamps[0]`` seconds after the stream
started (TUM's own clock; ``index / dataset.fps`` for formats without one).  A tracker that is ready
early waits for the next frame.  One that falls behind either takes every frame late (``queue``: the
latency grows) or skips to the newest frame that has arrived (``drop``: the skipped frames are never
read and are counted in :attr:`FrameStream.dropped`).
"""

from __future__ import annotations

import time
from typing import Callable, Iterator, Protocol

import numpy as np

from nerfslam.interfaces import Frame


class ObservedSequence(Protocol):
    timestamps: np.ndarray

    def __len__(self) -> int: ...

    def observation(self, i: int) -> Frame: ...


class FrameStream:
    """Iterates ``(frame, arrival_s)``: each frame the tracker gets, with the clock time it arrived
    (``time.perf_counter`` seconds; without real time, the moment it was handed over).

    Args:
        sequence: the frames, with ``timestamps (N,)`` in seconds.
        realtime: replay at the sequence's rate.
        policy: ``queue`` or ``drop`` (real time only).
        clock, sleep: the time source, replaceable in tests.
    """

    def __init__(self, sequence: ObservedSequence, realtime: bool = False, policy: str = "queue",
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep):
        if policy not in ("queue", "drop"):
            raise ValueError(f"realtime policy must be 'queue' or 'drop', got {policy!r}")
        self.sequence = sequence
        self.realtime = realtime
        self.policy = policy
        self.clock = clock
        self.sleep = sleep
        self.dropped = 0
        """Frames skipped so far under the ``drop`` policy."""

    def __iter__(self) -> Iterator[tuple[Frame, float]]:
        n = len(self.sequence)
        if not self.realtime:
            for i in range(n):
                yield self.sequence.observation(i), self.clock()
            return
        offsets = np.asarray(self.sequence.timestamps, dtype=np.float64)
        offsets = offsets - offsets[0]
        start = self.clock()
        i = 0
        while i < n:
            now = self.clock() - start
            if self.policy == "drop":
                newest = int(np.searchsorted(offsets, now, side="right")) - 1
                if newest > i:
                    self.dropped += newest - i
                    i = newest
            if offsets[i] > now:
                self.sleep(offsets[i] - now)
            yield self.sequence.observation(i), start + offsets[i]
            i += 1
