"""The capture thread of the camera node: grab, frame, hand over; reconnect a lost source.

:class:`Capture` owns the source and the :class:`~pbf_camera.framing.Framer` and runs in a
thread of its own, so frames are grabbed and published at the camera rate whatever the
executor does; jobs come from the executor thread through :meth:`Capture.arm`. A source that
is lost (:class:`~pbf_camera.sources.SourceLost`) closes the armed layer with the frames it
got, then is re-opened with exponential backoff (each attempt logged) until it is back.
No rclpy here: publishing and logging are callbacks.
"""

import threading
import time
from typing import Callable, Optional

from .framing import ArmResult, Decision, Frame, Framer, LayerClosed
from .sources import FrameSource, SourceLost

POLL = 0.05
"""Longest single wait of the loop [s] (grab timeout, timeout checks, stop)."""


class Capture:
    """Grab loop with layer framing and reconnection.

    Parameters
    ----------
    source : FrameSource
        An opened source.
    framer : Framer
        Layer framing.
    publish_frame : callable
        ``publish_frame(layer, sample, frame)`` for every frame of an armed layer.
    publish_done : callable
        ``publish_done(closed)`` for every closed layer (after its last frame).
    log : callable
        ``log(level, text, throttle)``, level one of 'info', 'warning', 'error';
        ``throttle`` True for messages that may repeat at the frame rate.
    reconnect_initial, reconnect_max : float
        First and longest wait between reconnection attempts [s] (doubling).
    stop_event : threading.Event, optional
        Ends the loop once set (default an event of its own, set by :meth:`stop`); a node
        gives its worker's (:class:`pbf_tools.worker.Worker`), which runs :meth:`run`.
    """

    def __init__(self, source: FrameSource, framer: Framer,
                 publish_frame: Callable[[int, int, Frame], None],
                 publish_done: Callable[[LayerClosed], None],
                 log: Callable[[str, str, bool], None], reconnect_initial: float = 0.5,
                 reconnect_max: float = 10.0,
                 stop_event: Optional[threading.Event] = None) -> None:
        self.source = source
        self.framer = framer
        self.publish_frame = publish_frame
        self.publish_done = publish_done
        self.log = log
        self.reconnect_initial = reconnect_initial
        self.reconnect_max = reconnect_max
        self.lock = threading.Lock()
        self.stop_event = stop_event if stop_event is not None else threading.Event()
        self.armed_event = threading.Event()
        self.connected = True
        self.losses = 0
        self.reconnects = 0
        self.latency_sum = 0.0
        self.latency_max = 0.0
        self.latency_count = 0
        self.thread: Optional[threading.Thread] = None
        self._exhausted_logged = False

    # ------------------------------------------------------------------ control

    def start(self) -> None:
        """Start the capture thread."""
        self.thread = threading.Thread(target=self.run, name='pbf_camera_capture', daemon=True)
        self.thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread and close the source."""
        self.stop_event.set()
        self.armed_event.set()
        if self.thread is not None:
            self.thread.join(timeout)
        self.source.close()

    def arm(self, layer: int, expected: int, sha256: str) -> ArmResult:
        """Arm the framer for a job (thread-safe); publishes a pre-empted layer's end."""
        with self.lock:
            result = self.framer.arm(layer, expected, sha256, time.monotonic())
            for closed in result.closed:
                self._done(closed)
            if self.framer.armed_layer is not None:
                self.armed_event.set()
        return result

    # ------------------------------------------------------------------ loop

    def run(self) -> None:
        """Grab until stopped (the thread's body); an unexpected error is logged, not fatal.

        Every wait of the loop is at most :data:`POLL`, so it ends within about that long
        (plus one frame's publishing) of the stop event.
        """
        while not self.stop_event.is_set():
            try:
                self._step()
            except Exception as exc:  # noqa: B902 - keep capturing whatever one step raised
                self.log('error', f'capture error: {type(exc).__name__}: {exc}', False)
                self.stop_event.wait(POLL)

    def _step(self) -> None:
        """One pass: reconnect, wait to be armed, or grab and handle one frame."""
        if not self.connected:
            self._reconnect()
            return
        if self.source.on_demand and self.framer.armed_layer is None:
            self.armed_event.wait(POLL)
            self.armed_event.clear()
            return
        try:
            frame = self.source.grab(POLL)
        except SourceLost as exc:
            self._lost(str(exc))
            return
        if frame is None:
            if getattr(self.source, 'exhausted', False) and not self._exhausted_logged:
                self._exhausted_logged = True
                self.log('warning', f'{self.source.describe()}: no more frames', False)
            self._poll()
            return
        self._handle(frame)

    def _handle(self, frame: Frame) -> None:
        with self.lock:
            decision = self.framer.frame(frame, time.monotonic())
            self._report(decision, frame)
            if decision.sample is not None:
                self.publish_frame(decision.layer, decision.sample, frame)
                latency = time.monotonic() - frame.capture_time
                self.latency_sum += latency
                self.latency_count += 1
                self.latency_max = max(self.latency_max, latency)
            if decision.closed is not None:
                self._done(decision.closed)

    def _report(self, decision: Decision, frame: Frame) -> None:
        if decision.unarmed:
            self.log('warning', f'frame dropped: not armed ({self.framer.unarmed_dropped} '
                     'dropped so far)', True)
        if decision.gap:
            self.log('warning', f'{decision.gap} frames lost by the camera before counter '
                     f'{frame.counter} ({self.framer.camera_dropped} so far)', True)
        if decision.rebased:
            self.log('warning', f'frame counter went back to {frame.counter}; numbering '
                     're-based', True)
        if frame.image is None:
            self.log('warning', f'failed buffer (counter {frame.counter}): {frame.error}',
                     True)

    def _poll(self) -> None:
        with self.lock:
            closed = self.framer.poll(time.monotonic())
            if closed is not None:
                self._done(closed)

    def _done(self, closed: LayerClosed) -> None:
        level = 'info' if closed.reason == 'complete' and not closed.dropped else 'warning'
        self.log(level, f'layer {closed.layer} closed ({closed.reason}): {closed.samples_sent}'
                 f' of {closed.expected} frames, {closed.dropped} lost by the camera', False)
        self.publish_done(closed)

    # ------------------------------------------------------------------ reconnection

    def _lost(self, reason: str) -> None:
        self.losses += 1
        self.connected = False
        self.log('error', f'camera lost: {reason}; reconnecting', False)
        self.source.close()
        with self.lock:
            closed = self.framer.lost()
            if closed is not None:
                self._done(closed)

    def _reconnect(self) -> None:
        delay = self.reconnect_initial
        attempt = 0
        while not self.stop_event.is_set():
            attempt += 1
            try:
                self.source.open()
            except Exception as exc:  # noqa: B902 - any failure of a reconnection is retried
                self.log('warning', f'reconnection attempt {attempt} failed: '
                         f'{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}; '
                         f'next in {delay:.2f} s', False)
                deadline = time.monotonic() + delay
                while not self.stop_event.is_set() and time.monotonic() < deadline:
                    self.stop_event.wait(min(POLL, max(0.0, deadline - time.monotonic())))
                    self._poll()
                delay = min(2 * delay, self.reconnect_max)
                continue
            self.connected = True
            self.reconnects += 1
            self.log('info', f'reconnected to {self.source.describe()} after {attempt} '
                     'attempt(s)', False)
            return

    def unfinished(self) -> Optional[str]:
        """Return ``'layer 3 unfinished: 412 of 2000 frames sent'`` while armed, else None."""
        cur = self.framer.current
        if cur is None:
            return None
        return f'layer {cur.layer} unfinished: {cur.sent} of {cur.expected} frames sent'

    def latency(self) -> dict:
        """Return capture-to-publish latency statistics [s] (mean, max, count)."""
        n = self.latency_count
        return {'mean': self.latency_sum / n if n else float('nan'),
                'max': self.latency_max, 'count': n}
