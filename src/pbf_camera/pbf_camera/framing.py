"""Layer framing of a camera's frame stream, without rclpy.

A :class:`Framer` is armed by each LayerJob (layer, expected samples). While armed, every
frame gets a sample number counted from 0 within the layer; the layer closes when the
expected count is reached, when frames stop for ``frame_timeout`` seconds, when no first
frame comes within ``start_timeout`` seconds, when the camera is lost, or when the next
layer's job arrives first. Frames that arrive while not armed are counted and dropped.

Frame counters (a Basler camera's block ID) number the samples: the first frame of a layer
is sample 0 and a later frame is sample ``counter - first counter``, so a frame the camera
or the transport lost leaves a hole in the layer (counted as dropped) instead of shifting
every later frame onto the wrong planned sample. A failed buffer (grabbed incompletely)
uses up its sample number the same way. A counter that goes backwards (a camera restart,
a wrap) re-bases the numbering at the next sample and is reported. Without counters
frames are numbered in arrival order.
"""

from dataclasses import dataclass, field
import math
from typing import Optional, Set, Tuple

import numpy as np

CLOSE_REASONS = ('complete', 'timeout', 'no_frames', 'lost', 'preempted')
"""Why a layer was closed."""


@dataclass
class Frame:
    """One grab of a source.

    Attributes
    ----------
    image : numpy.ndarray or None
        (height, width) uint8 mono8 image; None for a failed (incomplete) buffer.
    counter : int, optional
        The camera's frame counter (block ID), when it has one.
    timestamp_ns : int, optional
        The camera's own timestamp [ns] (0 or None when the device has none).
    x, y : float
        Laser position [mm] when the source knows it, else NaN.
    power : float
        Laser power [W] when the source knows it, else NaN.
    capture_time : float
        ``time.monotonic()`` when the grab returned (timeouts, latency).
    error : str
        Why a failed buffer failed.
    """

    image: Optional[np.ndarray]
    counter: Optional[int] = None
    timestamp_ns: Optional[int] = None
    x: float = math.nan
    y: float = math.nan
    power: float = math.nan
    capture_time: float = 0.0
    error: str = ''


@dataclass(frozen=True)
class LayerClosed:
    """A closed layer: what its LayerDone reports.

    Attributes
    ----------
    layer : int
        The layer.
    samples_sent : int
        Frames published for it.
    expected : int
        Samples its job expected.
    job_sha256 : str
        SHA-256 of its job file (from the LayerJob).
    reason : str
        One of :data:`CLOSE_REASONS`.
    dropped : int
        Samples of the layer the camera lost (counter gaps, failed buffers).
    """

    layer: int
    samples_sent: int
    expected: int
    job_sha256: str
    reason: str
    dropped: int


@dataclass(frozen=True)
class Decision:
    """What to do with one frame.

    Attributes
    ----------
    layer, sample : int or None
        Publish the frame as this sample of this layer; None: do not publish it.
    closed : LayerClosed or None
        A layer that this frame closed (publish its LayerDone after the frame).
    unarmed : bool
        The frame came while not armed and was dropped.
    gap : int
        Samples lost just before this frame.
    rebased : bool
        The frame counter went backwards; numbering re-based.
    """

    layer: Optional[int] = None
    sample: Optional[int] = None
    closed: Optional[LayerClosed] = None
    unarmed: bool = False
    gap: int = 0
    rebased: bool = False


@dataclass(frozen=True)
class ArmResult:
    """The outcome of a job.

    Attributes
    ----------
    armed : bool
        The framer is now armed for the job's layer.
    reason : str
        Why a job was ignored (empty when armed).
    closed : tuple of LayerClosed
        Layers the job closed: the one it pre-empted, then its own when it expects no
        samples.
    """

    armed: bool
    reason: str = ''
    closed: Tuple[LayerClosed, ...] = ()


@dataclass
class _Armed:
    layer: int
    expected: int
    sha: str
    armed_at: float
    sent: int = 0
    next_sample: int = 0
    dropped: int = 0
    base: Optional[int] = None
    last_frame: Optional[float] = None


@dataclass
class Framer:
    """Numbers the frames of armed layers and decides when each layer ends.

    Parameters
    ----------
    frame_timeout : float
        Close an armed layer this long [s] after its last frame.
    start_timeout : float
        Close an armed layer that got no frame this long [s] after its job (0: wait
        forever, e.g. a hardware-triggered camera waiting for the laser).
    """

    frame_timeout: float = 1.0
    start_timeout: float = 0.0
    unarmed_dropped: int = 0
    camera_dropped: int = 0
    published: int = 0
    closed_layers: Set[int] = field(default_factory=set)
    current: Optional[_Armed] = None

    def __post_init__(self) -> None:
        if not self.frame_timeout > 0:
            raise ValueError(f'frame_timeout must be > 0, got {self.frame_timeout!r}')
        if not self.start_timeout >= 0:
            raise ValueError(f'start_timeout must be >= 0, got {self.start_timeout!r}')

    @property
    def armed_layer(self) -> Optional[int]:
        """Return the armed layer, or None."""
        return None if self.current is None else self.current.layer

    def arm(self, layer: int, expected: int, sha256: str, now: float) -> ArmResult:
        """Arm for a layer's job.

        Parameters
        ----------
        layer : int
            The job's layer.
        expected : int
            Samples the job expects.
        sha256 : str
            SHA-256 of its job file (copied into the LayerDone).
        now : float
            ``time.monotonic()``.

        Returns
        -------
        ArmResult
            A job for the armed layer or for a closed one is ignored (a latched job
            delivered again); a job for another layer pre-empts the armed one.
        """
        layer, expected = int(layer), int(expected)
        if expected < 0:
            raise ValueError(f'expected samples must be >= 0, got {expected}')
        if self.current is not None and self.current.layer == layer:
            return ArmResult(False, f'layer {layer} is already armed')
        if layer in self.closed_layers:
            return ArmResult(False, f'layer {layer} was already closed')
        closed = [self._close('preempted')] if self.current is not None else []
        self.current = _Armed(layer, expected, sha256, now)
        if expected == 0:
            closed.append(self._close('complete'))
        return ArmResult(True, '', tuple(closed))

    def frame(self, frame: Frame, now: float) -> Decision:
        """Decide the sample number of one grabbed image, or drop it."""
        cur = self.current
        if cur is None:
            self.unarmed_dropped += 1
            return Decision(unarmed=True)
        sample, gap, rebased = cur.next_sample, 0, False
        if frame.counter is not None:
            if cur.base is None:
                cur.base = int(frame.counter)
            sample = int(frame.counter) - cur.base
            if sample < cur.next_sample:
                rebased = True
                sample = cur.next_sample
                cur.base = int(frame.counter) - sample
            gap = sample - cur.next_sample
        cur.last_frame = now
        if sample >= cur.expected:
            # A gap ran past the layer's end: the layer is complete and this frame is not
            # one of its samples.
            cur.dropped += cur.expected - cur.next_sample
            self.camera_dropped += cur.expected - cur.next_sample
            closed = self._close('complete')
            self.unarmed_dropped += 1
            return Decision(closed=closed, unarmed=True, gap=gap, rebased=rebased)
        cur.dropped += gap
        self.camera_dropped += gap
        cur.next_sample = sample + 1
        layer = cur.layer
        if frame.image is None:
            cur.dropped += 1
            self.camera_dropped += 1
            out_sample = None
        else:
            cur.sent += 1
            self.published += 1
            out_sample = sample
        closed = self._close('complete') if cur.next_sample >= cur.expected else None
        return Decision(layer=layer if out_sample is not None else None, sample=out_sample,
                        closed=closed, gap=gap, rebased=rebased)

    def poll(self, now: float) -> Optional[LayerClosed]:
        """Close the armed layer when its frames stopped (or never started) in time."""
        cur = self.current
        if cur is None:
            return None
        if cur.last_frame is not None:
            if now - cur.last_frame >= self.frame_timeout:
                return self._close('timeout')
        elif self.start_timeout > 0 and now - cur.armed_at >= self.start_timeout:
            return self._close('no_frames')
        return None

    def lost(self) -> Optional[LayerClosed]:
        """Close the armed layer because the camera was lost."""
        if self.current is None:
            return None
        return self._close('lost')

    def _close(self, reason: str) -> LayerClosed:
        cur = self.current
        self.current = None
        self.closed_layers.add(cur.layer)
        return LayerClosed(cur.layer, cur.sent, cur.expected, cur.sha, reason, cur.dropped)
