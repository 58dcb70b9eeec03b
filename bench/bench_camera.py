# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Camera node: sustained publish rate and capture-to-delivery latency (folder, emulated pylon).

Prints JSON lines ``{"name", "value", "unit", "baseline", "ratio"}``; every baseline is
measured in the same command:

- ``camera_<src>_publish_rate``: frames/s of one layer published by ``camera_node`` (its own
  process, as deployed) and received by a subscriber in this process, from the first frame
  to the LayerDone; baseline: the source's raw grab rate in this process (no ROS, no
  publishing), ``ratio`` = value / baseline.
- ``camera_<src>_vs_camera_rate``: the same rate against the 2,000 frames/s of the
  machine's camera (target for the folder source: ratio >= 1).
- ``camera_<src>_latency_mean_ms`` / ``_p99_ms`` (paced sources only: the folder replayed
  at 2 kHz, the emulated camera): receive time minus the frame's header stamp (the capture
  time, system clock); baseline: one 2 kHz camera period (0.5 ms),
  ``ratio`` = baseline / value (higher is better).

The emulated camera (``PYLON_CAMEMU=1``) free-runs at ``frame_rate`` 2000 with a 100 us
exposure. ``--frames`` sets the layer length (default 6000).
"""

import argparse
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

os.environ.setdefault('PYLON_CAMEMU', '1')

from benchlib import emit, ros_peer  # noqa: E402
import cv2  # noqa: E402
import numpy as np  # noqa: E402

CAMERA_RATE = 2000.0


def write_frames(folder: Path, n: int) -> None:
    """Write ``n`` 64 x 64 melt-pool-like PNG frames (a moving bright spot on dark)."""
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        img = rng.integers(0, 12, (64, 64), dtype=np.uint8)
        cv2.circle(img, (20 + k % 24, 32), 6, 240, -1)
        cv2.imwrite(str(folder / f'frame_{k:06d}.png'), img)


def raw_rate(source, n: int) -> float:
    """Return frames/s of ``source.grab`` alone over ``n`` frames."""
    source.open()
    try:
        got = 0
        t0 = time.perf_counter()
        while got < n:
            if source.grab(0.1) is not None:
                got += 1
        return got / (time.perf_counter() - t0)
    finally:
        source.close()


def run_node(params: dict, frames: int, timeout: float):
    """Start camera_node in a process, arm one layer, return (rate, latencies [s], sent)."""
    from pbf_interfaces.msg import LayerDone, LayerJob, MeltPoolFrame
    from pbf_tools import qos
    from pbf_tools.procs import allocate_domain

    lock = allocate_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    cmd = ['ros2', 'run', 'pbf_camera', 'camera_node', '--ros-args']
    for k, v in params.items():
        cmd += ['-p', f'{k}:={v}']
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    ctx, node, ex = ros_peer(lock.domain_id, 'bench_camera_peer')
    recv = []
    dones = []
    clock = node.get_clock()

    def on_frame(msg):
        now = clock.now().nanoseconds
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        recv.append((time.perf_counter(), (now - stamp) * 1e-9))

    node.create_subscription(MeltPoolFrame, 'pbf/melt_pool', on_frame, qos.STREAM_QOS)
    node.create_subscription(LayerDone, 'pbf/layer_done', dones.append, qos.LATCHED_SUB_QOS)
    pub = node.create_publisher(LayerJob, 'pbf/job', qos.LATCHED_QOS)
    try:
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() < 1 or node.count_publishers('pbf/melt_pool') < 1:
            if time.monotonic() > deadline or proc.poll() is not None:
                log.seek(0)
                raise RuntimeError('camera_node did not come up:\n' + log.read().decode())
            ex.spin_once(timeout_sec=0.05)
        # let the frame writer match this reader before arming
        t_match = time.monotonic() + 1.0
        while time.monotonic() < t_match:
            ex.spin_once(timeout_sec=0.05)
        pub.publish(LayerJob(layer=0, num_samples=frames, sample_rate=CAMERA_RATE))
        deadline = time.monotonic() + timeout
        while not (dones and len(recv) >= dones[0].samples_sent):
            if time.monotonic() > deadline:
                raise RuntimeError(f'timeout: {len(recv)} frames, LayerDone {dones}')
            ex.spin_once(timeout_sec=0.05)
    finally:
        node.destroy_node()
        ctx.try_shutdown()
        proc.send_signal(2)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        lock.release()
    times = np.array([t for t, _ in recv])
    lat = np.array([d for _, d in recv])
    rate = (len(times) - 1) / (times[-1] - times[0])
    return rate, lat, dones[0].samples_sent


def report(name: str, rate: float, raw: float, lat: np.ndarray) -> None:
    """Print the rate lines (and latency lines when ``lat`` is given)."""
    emit(f'camera_{name}_publish_rate', rate, 'frames/s', raw, rate / raw)
    emit(f'camera_{name}_vs_camera_rate', rate, 'frames/s', CAMERA_RATE, rate / CAMERA_RATE)
    if lat is None:
        return
    period_ms = 1000.0 / CAMERA_RATE
    mean, p99 = 1000.0 * float(lat.mean()), 1000.0 * float(np.percentile(lat, 99))
    emit(f'camera_{name}_latency_mean_ms', mean, 'ms', period_ms, period_ms / mean)
    emit(f'camera_{name}_latency_p99_ms', p99, 'ms', period_ms, period_ms / p99)


def main() -> int:
    """Run the benchmark; return the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--frames', type=int, default=6000)
    parser.add_argument('--only', choices=('folder', 'pylon'), default=None)
    args, _ = parser.parse_known_args()
    from pbf_camera.sources import FolderSource, PylonSource
    with tempfile.TemporaryDirectory() as tmp:
        if args.only in (None, 'folder'):
            folder = Path(tmp) / 'frames'
            write_frames(folder, args.frames)
            raw = raw_rate(FolderSource(str(folder)), args.frames)
            rate, lat, sent = run_node({'source': 'folder', 'folder_path': str(folder)},
                                       args.frames, 120.0)
            assert sent == args.frames, f'folder: {sent} of {args.frames} frames'
            # as fast as published: the rate (latency is then the subscriber's queue)
            report('folder', rate, raw, None)
            rate, lat, sent = run_node({'source': 'folder', 'folder_path': str(folder),
                                        'replay_rate': CAMERA_RATE}, args.frames, 120.0)
            assert sent == args.frames, f'folder: {sent} of {args.frames} frames'
            report('folder_paced_2khz', rate, raw, lat)
        if args.only in (None, 'pylon'):
            settings = {'frame_rate': CAMERA_RATE, 'exposure_us': 100.0}
            raw = raw_rate(PylonSource(**settings), args.frames)
            rate, lat, sent = run_node({'source': 'pylon', **settings}, args.frames, 120.0)
            print(f'# pylon emulation: {sent} of {args.frames} frames', file=sys.stderr)
            report('pylon_emulated', rate, raw, lat)
    return 0


if __name__ == '__main__':
    sys.exit(main())
