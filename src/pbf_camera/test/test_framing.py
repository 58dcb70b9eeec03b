# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Layer framing, the capture loop and the sources, without rclpy."""

import math
import threading

import cv2
import numpy as np
from pbf_camera.capture import Capture
from pbf_camera.framing import Frame, Framer
from pbf_camera.sources import fit_roi, FolderSource, OpenCvSource, SourceError, SourceLost
from pbf_camera.sources import to_mono8
import pytest

IMG = np.zeros((4, 4), np.uint8)


def frame(counter=None, image=IMG):
    return Frame(image, counter=counter)


# ---------------------------------------------------------------------------- Framer


def test_numbers_from_zero_and_closes_at_expected_count():
    f = Framer(frame_timeout=1.0)
    assert f.arm(3, 4, 'abc', now=0.0).armed
    samples = [f.frame(frame(), 0.1) for _ in range(4)]
    assert [d.sample for d in samples] == [0, 1, 2, 3]
    assert all(d.layer == 3 for d in samples)
    closed = samples[-1].closed
    assert closed is not None and samples[2].closed is None
    assert (closed.layer, closed.samples_sent, closed.expected, closed.job_sha256,
            closed.reason, closed.dropped) == (3, 4, 4, 'abc', 'complete', 0)
    assert f.armed_layer is None


def test_unarmed_frames_are_counted_and_dropped():
    f = Framer()
    d = f.frame(frame(), 0.0)
    assert d.unarmed and d.sample is None
    f.arm(0, 1, '', 0.0)
    f.frame(frame(), 0.0)
    assert f.frame(frame(), 0.0).unarmed
    assert f.unarmed_dropped == 2 and f.published == 1


def test_counter_gaps_leave_holes_and_count_drops():
    f = Framer()
    f.arm(0, 6, '', 0.0)
    out = [f.frame(frame(c), 0.0) for c in (100, 101, 104, 105)]
    assert [d.sample for d in out] == [0, 1, 4, 5]
    assert out[2].gap == 2
    assert out[-1].closed.samples_sent == 4 and out[-1].closed.dropped == 2
    assert f.camera_dropped == 2


def test_gap_past_the_end_completes_the_layer():
    f = Framer()
    f.arm(0, 3, '', 0.0)
    f.frame(frame(10), 0.0)
    d = f.frame(frame(20), 0.0)
    assert d.sample is None and d.closed.reason == 'complete'
    assert d.closed.samples_sent == 1 and d.closed.dropped == 2


def test_failed_buffer_uses_its_sample():
    f = Framer()
    f.arm(0, 3, '', 0.0)
    out = [f.frame(Frame(img, counter=c), 0.0) for img, c in ((IMG, 7), (None, 8), (IMG, 9))]
    assert [d.sample for d in out] == [0, None, 2]
    assert out[-1].closed.samples_sent == 2 and out[-1].closed.dropped == 1


def test_counter_going_back_rebases():
    f = Framer()
    f.arm(0, 10, '', 0.0)
    out = [f.frame(frame(c), 0.0) for c in (50, 51, 0, 1)]
    assert [d.sample for d in out] == [0, 1, 2, 3]
    assert out[2].rebased and not out[3].rebased


def test_frame_timeout_closes_with_the_count_received():
    f = Framer(frame_timeout=0.5, start_timeout=0.0)
    f.arm(1, 100, 's', 0.0)
    assert f.poll(1000.0) is None  # no first frame and no start timeout: keep waiting
    f.frame(frame(), 1000.0)
    f.frame(frame(), 1000.1)
    assert f.poll(1000.5) is None
    closed = f.poll(1000.6)
    assert (closed.reason, closed.samples_sent) == ('timeout', 2)


def test_start_timeout_closes_an_empty_layer():
    f = Framer(frame_timeout=0.5, start_timeout=2.0)
    f.arm(1, 100, '', 0.0)
    assert f.poll(1.9) is None
    assert f.poll(2.0).reason == 'no_frames'


def test_jobs_preempt_repeat_and_empty():
    f = Framer()
    f.arm(0, 10, '', 0.0)
    f.frame(frame(), 0.0)
    assert not f.arm(0, 10, '', 0.0).armed  # latched job delivered again
    r = f.arm(1, 10, '', 0.0)
    assert r.armed and [(c.layer, c.reason) for c in r.closed] == [(0, 'preempted')]
    assert not f.arm(0, 10, '', 0.0).armed  # a closed layer is not re-armed
    r = f.arm(2, 0, '', 0.0)
    assert [(c.layer, c.reason) for c in r.closed] == [(1, 'preempted'), (2, 'complete')]
    assert f.armed_layer is None


def test_lost_closes_and_bad_settings():
    f = Framer()
    assert f.lost() is None
    f.arm(0, 10, '', 0.0)
    f.frame(frame(), 0.0)
    assert f.lost().reason == 'lost'
    with pytest.raises(ValueError, match='frame_timeout'):
        Framer(frame_timeout=0.0)
    with pytest.raises(ValueError, match='expected'):
        Framer().arm(0, -1, '', 0.0)


# ---------------------------------------------------------------------------- capture


class FakeSource:
    """Gives numbered frames; raises SourceLost once at a set frame; opens fail n times."""

    on_demand = True

    def __init__(self, lose_at=None, failed_opens=0):
        self.k = 0
        self.lose_at = lose_at
        self.failed_opens = failed_opens
        self.opens = 0
        self.closes = 0

    def describe(self):
        return 'fake'

    def open(self):  # noqa: A003
        self.opens += 1
        if self.failed_opens:
            self.failed_opens -= 1
            raise SourceError('not there yet')
        self.k = 0

    def grab(self, timeout):
        if self.lose_at is not None and self.k == self.lose_at:
            self.lose_at = None
            raise SourceLost('unplugged')
        self.k += 1
        return Frame(IMG, counter=self.k - 1)

    def close(self):
        self.closes += 1


def run_capture(source, jobs, timeout=10.0):
    """Run a Capture over ``jobs`` (layer, expected) one after the other; return its output."""
    published, dones, logs = [], [], []
    done_event = threading.Event()

    def on_done(closed):
        dones.append(closed)
        done_event.set()

    cap = Capture(source, Framer(frame_timeout=5.0), lambda *a: published.append(a[:2]),
                  on_done, lambda lv, text, th: logs.append((lv, text)),
                  reconnect_initial=0.001, reconnect_max=0.004)
    cap.start()
    try:
        for layer, expected in jobs:
            done_event.clear()
            assert cap.arm(layer, expected, '').armed
            assert done_event.wait(timeout), f'layer {layer} did not close'
    finally:
        cap.stop()
    return cap, published, dones, logs


def test_capture_lost_mid_layer_closes_then_recovers():
    src = FakeSource(lose_at=7, failed_opens=3)
    cap, published, dones, logs = run_capture(src, [(0, 20), (1, 5)])
    assert [(d.layer, d.reason, d.samples_sent) for d in dones] == \
        [(0, 'lost', 7), (1, 'complete', 5)]
    assert [s for layer, s in published if layer == 0] == list(range(7))
    assert [s for layer, s in published if layer == 1] == list(range(5))
    assert src.opens == 4 and cap.losses == 1 and cap.reconnects == 1
    assert sum('reconnection attempt' in t for _, t in logs) == 3
    assert any('reconnected' in t for _, t in logs)
    assert cap.latency()['count'] == 12


# ---------------------------------------------------------------------------- sources


def test_mono8_and_roi():
    colour = np.zeros((10, 12, 3), np.uint8)
    colour[..., 1] = 200
    assert to_mono8(colour).shape == (10, 12)
    assert to_mono8(np.full((2, 2), 0x1234, np.uint16))[0, 0] == 0x12
    with pytest.raises(SourceError, match='unsupported'):
        to_mono8(np.zeros((2, 2), np.float32))
    img = np.arange(100, dtype=np.uint8).reshape(10, 10)
    assert fit_roi(img, 4, 2, 1, 3, 'crop')[0, 0] == 31
    assert fit_roi(img, 4, 4, -1, -1, 'crop')[0, 0] == 33
    assert fit_roi(img, 5, 5, 0, 0, 'resize').shape == (5, 5)
    with pytest.raises(SourceError, match='does not fit'):
        fit_roi(img, 8, 8, 5, 0, 'crop')


def test_folder_source(tmp_path):
    for k in range(3):
        cv2.imwrite(str(tmp_path / f'img_{k}.png'), np.full((64, 64), 10 * k, np.uint8))
    (tmp_path / 'notes.txt').write_text('ignored')
    (tmp_path / 'pos.csv').write_text('x,y,power\n1.5,2.5,250\n,,\n3,4,260\n')
    src = FolderSource(str(tmp_path), csv_path=str(tmp_path / 'pos.csv'))
    src.open()
    frames = [src.grab(0.1) for _ in range(4)]
    assert [int(f.image[0, 0]) for f in frames[:3]] == [0, 10, 20]
    assert [f.counter for f in frames[:3]] == [0, 1, 2]
    assert (frames[0].x, frames[0].y, frames[0].power) == (1.5, 2.5, 250.0)
    assert math.isnan(frames[1].x) and frames[2].power == 260.0
    assert frames[3] is None and src.exhausted


def test_folder_source_errors(tmp_path):
    with pytest.raises(SourceError, match='not a readable directory'):
        FolderSource(str(tmp_path / 'missing')).open()
    with pytest.raises(SourceError, match='no image files'):
        FolderSource(str(tmp_path)).open()
    cv2.imwrite(str(tmp_path / 'a.png'), np.zeros((32, 32), np.uint8))
    with pytest.raises(SourceError, match='does not fit'):
        FolderSource(str(tmp_path)).open()
    (tmp_path / 'bad.csv').write_text('x,y\nfoo,1\n')
    with pytest.raises(SourceError, match='not a number'):
        FolderSource(str(tmp_path), 32, 32, csv_path=str(tmp_path / 'bad.csv')).open()


def test_opencv_video_file(tmp_path):
    path = tmp_path / 'clip.avi'
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'MJPG'), 30.0, (80, 80))
    assert writer.isOpened()
    for k in range(5):
        writer.write(np.full((80, 80, 3), 40 * k, np.uint8))
    writer.release()
    src = OpenCvSource(video_path=str(path), offset_x=-1, offset_y=-1)
    src.open()
    frames = [src.grab(0.1) for _ in range(6)]
    assert all(f.image.shape == (64, 64) and f.image.dtype == np.uint8 for f in frames[:5])
    assert [round(float(f.image.mean()) / 40) for f in frames[:5]] == [0, 1, 2, 3, 4]
    assert frames[5] is None
    src.close()
    with pytest.raises(SourceError, match='not a readable file'):
        OpenCvSource(video_path=str(tmp_path / 'none.avi')).open()
    with pytest.raises(SourceError, match='cannot open'):
        OpenCvSource(device_index=63).open()
