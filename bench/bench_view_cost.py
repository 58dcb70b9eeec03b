# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""What watching costs the 2 kHz path: the viewer topics and the live view, on against off.

Each round starts a voxelizer and a sim plant node (``ros2 run``) on a ROS domain of their
own, either with everything a viewer gets turned off (``image_rate:=0``,
``map_images:=false``, ``live_period:=0``, ``diagnostic_period:=0``, no view) or with the
defaults and a ``pbf view`` process serving the build. Rounds alternate off, on, off, on, so
that a drift of the shared machine hits both alike; each figure is the median of its three
rounds. In each round:

* this process publishes the prism's layers 0-2 as the bridge would and waits for their
  maps; the plant's real-time factor is the layers' scan time over its simulation plus
  publishing time (from its log), so the image topic's cost is in it, and its CPU seconds
  per 1,000 frames (from /proc) are the same cost without the other processes' load;
* the plant is stopped and two large layers of the half ellipsoid (3, 4) are sent to the
  voxelizer as one burst each (prebuilt frames, as fast as DDS takes them): its capacity
  in frames per second, zero loss required, and its CPU seconds per 1,000 frames.

Printed: ``view_on_plant_rtf``, ``view_on_plant_cpu_per_1000_frames``,
``view_on_voxelizer_fps`` and ``view_on_voxelizer_cpu_per_1000_frames``, each with the off
rounds' median as its baseline and ``ratio`` = on / off.
"""

import re
import sys
import time

from benchlib import constant_job, cpu_seconds, emit, RosPeer
import numpy as np

OFF = {'voxelizer': ['map_images:=false', 'live_period:=0.0', 'diagnostic_period:=0.0'],
       'sim_plant': ['image_rate:=0.0', 'diagnostic_period:=0.0']}
PLANT = ['mesh_size:=0.2', 'window_layers:=4', 'wait_for_subscribers:=1']
ROUNDS = 3
"""Pairs of rounds (off, on); each figure is the median of its rounds."""
BURST_LAYERS = (3, 4)
"""Half-ellipsoid layers of the burst (near its largest, and not the prism's 0-2, which the
voxelizer has published by then and would ignore)."""
LOG_LINE = re.compile(r'layer (\d+): \d+ frames, scan ([\d.]+) s, thermal ([\d.]+) s, '
                      r'render ([\d.]+) s, publish ([\d.]+) s')


def ros_args(params):
    out = ['--ros-args']
    for p in params:
        out += ['-p', p]
    return out


def one_round(on: bool, rng) -> dict:
    """Run one round (viewer things on or off); return its plant RTF and voxelizer figures."""
    from rclpy.serialization import serialize_message

    from pbf_core.geometry import half_ellipsoid, make_part
    from pbf_core.scanpath import part_grid, ScanParams
    from pbf_interfaces.msg import LayerDone, LayerJob, MeltPoolFrame, VoxelMap
    from pbf_tools.conversions import frame_msg
    from pbf_tools.qos import LATCHED_QOS, STREAM_QOS

    scan = ScanParams(voxel_size=0.5)
    peer = RosPeer('bench_view_', 'bench_view_cost')
    node, tmp, group = peer.node, peer.tmp, peer.group
    maps = {}
    node.create_subscription(VoxelMap, '/pbf/voxel_map', lambda m: maps.update({m.layer: m}),
                             LATCHED_QOS)
    pub_job = node.create_publisher(LayerJob, '/pbf/job', LATCHED_QOS)
    pub_frame = node.create_publisher(MeltPoolFrame, '/pbf/melt_pool', STREAM_QOS)
    pub_done = node.create_publisher(LayerDone, '/pbf/layer_done', LATCHED_QOS)

    def spin_until(cond, timeout, what):
        peer.spin_until(cond, timeout, f'bench_view_cost: {what}', 0.02)

    def send_job(part, grid, layer):
        plan, job = constant_job(part, grid, layer, scan, tmp)
        pub_job.publish(job)
        return plan, job.sha256

    try:
        vox = group.start('voxelizer', ['ros2', 'run', 'pbf_voxelizer', 'voxelizer_node']
                          + ros_args([f'output_dir:={tmp / "layers"}']
                                     + ([] if on else OFF['voxelizer'])))
        plant = group.start('sim_plant', ['ros2', 'run', 'pbf_sim_plant', 'sim_plant_node']
                            + ros_args(PLANT + ([] if on else OFF['sim_plant'])))
        if on:
            group.start('view', [sys.executable, '-m', 'pbf_tools.cli', 'view', '--port', '0'])
        spin_until(lambda: pub_job.get_subscription_count() >= 2
                   and node.count_subscribers('/pbf/melt_pool') >= 1
                   and (not on or node.count_subscribers('/pbf/melt_pool/image_raw') >= 1),
                   60, 'nodes did not start')
        prism = make_part('prism', layer_thickness=0.04)
        prism_grid = part_grid(prism, 0.5, 1.0)
        plant_cpu0 = cpu_seconds(plant.popen.pid)
        for layer in range(3):
            send_job(prism, prism_grid, layer)
            spin_until(lambda: layer in maps, 120, f'no map of prism layer {layer}')
        log = (tmp / 'logs' / 'sim_plant.log').read_text()
        rows = [tuple(map(float, m.groups()[1:])) for m in LOG_LINE.finditer(log)]
        scan_s = sum(r[0] for r in rows)
        busy_s = sum(r[1] + r[2] + r[3] for r in rows)
        plant_cpu = cpu_seconds(plant.popen.pid) - plant_cpu0
        plant_frames = sum(maps[layer].samples_expected for layer in range(3))
        group.stop_one(plant)
        part = half_ellipsoid()
        grid = part_grid(part, 0.5, 1.0)
        frames_total, busy, cpu = 0, 0.0, 0.0
        for layer in BURST_LAYERS:
            plan, sha = send_job(part, grid, layer)
            frames = [serialize_message(frame_msg(
                layer, k, (rng.random((64, 64)) * 120).astype(np.uint8)))
                for k in range(plan.num_samples)]
            vlog = tmp / 'logs' / 'voxelizer.log'
            spin_until(lambda: f'layer {layer}: expecting' in vlog.read_text(), 30,
                       f'the voxelizer did not read layer {layer}')
            cpu0 = cpu_seconds(vox.popen.pid)
            t0 = time.perf_counter()
            for raw in frames:
                pub_frame.publish(raw)
            pub_done.publish(LayerDone(layer=layer, samples_sent=plan.num_samples,
                                       job_sha256=sha))
            spin_until(lambda: layer in maps, 120, f'no map of layer {layer}')
            busy += time.perf_counter() - t0
            cpu += cpu_seconds(vox.popen.pid) - cpu0
            m = maps[layer]
            if m.samples_received != m.samples_expected:
                raise SystemExit(f'bench_view_cost: layer {layer} lost frames')
            frames_total += plan.num_samples
        return {'rtf': scan_s / busy_s, 'plant_cpu_per_1000': plant_cpu / plant_frames * 1000,
                'fps': frames_total / busy, 'cpu_per_1000': cpu / frames_total * 1000}
    finally:
        peer.close()


def main() -> None:
    rng = np.random.default_rng(0)
    runs = {False: [], True: []}
    for on in (False, True) * ROUNDS:
        runs[on].append(one_round(on, rng))
        print(f'# round viewer {"on" if on else "off"}: {runs[on][-1]}', file=sys.stderr)

    def median(on, key):
        return float(np.median([r[key] for r in runs[on]]))

    for key, name, unit, digits in (
            ('rtf', 'view_on_plant_rtf', 'x real time', 3),
            ('plant_cpu_per_1000', 'view_on_plant_cpu_per_1000_frames', 's', 4),
            ('fps', 'view_on_voxelizer_fps', 'frames/s', 0),
            ('cpu_per_1000', 'view_on_voxelizer_cpu_per_1000_frames', 's', 4)):
        on, off = median(True, key), median(False, key)
        emit(name, round(on, digits), unit, round(off, digits), round(on / off, 3))


if __name__ == '__main__':
    sys.exit(main())
