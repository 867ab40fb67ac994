"""How tracker output reaches the run loop: tracked in the loop's own thread, or in a thread of its own.

The tracker's side is one generator, :func:`tracking_events`: a :class:`Tracked` per frame and one for
the tracker's ``finish()``.  :class:`SyncFeed` runs it in the caller's thread, a given number of frames
per call (offline and interleaved modes); :class:`ThreadFeed` runs it in a thread of its own and
queues what it yields, so that the tracker never waits for the mapper (concurrent mode).  Either way
the loop receives the events in order, in its own thread, so that the mapper and the callbacks are
only ever touched from there.

A thread and not a process, measured: the dense BA tracker (diorama, 100 frames, one thread each)
made 10.0 frames/s beside a mapper looping in a thread of this process, 8.1-9.8 beside one in a
process of its own, and 11.0 alone; the interpreter lock costs nothing that a process would win back,
and the slowdown is the other core's load (#18's closing note).
"""

from __future__ import annotations

import dataclasses
import itertools
import queue
import threading
import time
from typing import Iterator

from nerfslam.engine.frame_stream import FrameStream
from nerfslam.interfaces import KeyframePacket, Tracker


class TrackerError(RuntimeError):
    """The tracker raised; the message names the frame, the cause is the tracker's own error."""


@dataclasses.dataclass
class Tracked:
    """One call of the tracker.

    Attributes:
        frame_index: the frame tracked, or None for the ``finish()`` after the last frame.
        arrival_s: when the frame arrived (``time.perf_counter`` seconds; see :class:`FrameStream`).
        done_s: when the tracker returned.
        seconds: time inside the tracker.
        packet: what it sent, if anything.
        dropped: frames the stream has dropped so far.
    """

    frame_index: int | None
    arrival_s: float
    done_s: float
    seconds: float
    packet: KeyframePacket | None
    dropped: int


def tracking_events(stream: FrameStream, tracker: Tracker) -> Iterator[Tracked]:
    """Track every frame of ``stream``, then finish; raises :class:`TrackerError` naming the frame."""
    for frame, arrival in itertools.chain(stream, [(None, None)]):
        start = time.perf_counter()
        try:
            packet = tracker.track(frame) if frame is not None else tracker.finish()
        except Exception as error:
            where = f"on frame {frame.index}" if frame is not None else "in finish() after the last frame"
            raise TrackerError(f"the tracker failed {where}: {type(error).__name__}: {error}") from error
        done = time.perf_counter()
        yield Tracked(None if frame is None else frame.index, start if arrival is None else arrival, done,
                      done - start, packet, stream.dropped)


class SyncFeed:
    """Tracks ``frames_per_pump`` frames in the caller's thread at each :meth:`pump`."""

    def __init__(self, events: Iterator[Tracked], frames_per_pump: int):
        self.events = events
        self.frames_per_pump = frames_per_pump

    def pump(self, wait: bool) -> Iterator[Tracked]:
        """The next ``frames_per_pump`` events, tracked now (``wait`` changes nothing: they always come)."""
        return itertools.islice(self.events, self.frames_per_pump)

    def close(self) -> None:
        self.events.close()


class ThreadFeed:
    """Runs the tracker in a daemon thread; :meth:`pump` hands over what it has sent since."""

    JOIN_TIMEOUT_S = 60.0
    """How long :meth:`close` waits for a tracker call in progress to return."""

    def __init__(self, events: Iterator[Tracked]):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(events,), name="nerfslam-tracker", daemon=True)
        self._thread.start()

    def _run(self, events: Iterator[Tracked]) -> None:
        try:
            for event in events:
                self._queue.put(event)
                if self._stop.is_set():
                    return
        except BaseException as error:  # handed to the loop's thread, which raises it
            self._queue.put(error)

    def pump(self, wait: bool) -> Iterator[Tracked]:
        """The events queued so far, in order; with ``wait``, blocks for at least one.  Raises the
        tracker's error where it comes in the order."""
        try:
            item = self._queue.get(block=wait)
            while True:
                if isinstance(item, BaseException):
                    raise item
                yield item
                item = self._queue.get_nowait()
        except queue.Empty:
            return

    def close(self) -> None:
        """Ask the tracker to stop after its current frame and wait for it."""
        self._stop.set()
        self._thread.join(self.JOIN_TIMEOUT_S)
