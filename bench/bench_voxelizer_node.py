# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Voxelizer node capacity over DDS and layer-end latency.

A voxelizer node runs in its own process (``ros2 run pbf_voxelizer voxelizer_node``); this
process publishes, for each of a few half-ellipsoid layers (the largest one first), the
layer's LayerJob, all its frames as fast as the publisher can (RELIABLE + KEEP_ALL, bytes
prebuilt) and its LayerDone, then waits for the VoxelMap. Reported:

* ``voxelizer_node_fps``: frames per second from the first frame to the map, over the
  layers after the first (sent as one burst each), with zero loss required
  (``samples_received == samples_expected``); baseline the 2 kHz camera, ``ratio`` =
  capacity / camera rate (target >= 5, i.e. 10,000 frames/s);
* ``voxelizer_node_cpu_per_1000_frames``: CPU seconds (user + system, from /proc) the node
  spent per 1,000 frames of those burst layers; baseline the 0.5 s that 1,000 frames last
  at 2 kHz;
* ``voxelizer_layer_end_ms``: LayerDone published -> VoxelMap received for the largest
  layer, whose frames are sent at the camera's 2 kHz; baseline the 100 ms target;
* ``layer_end_to_power_table_ms``: LayerDone published -> PowerTable received (voxelizer
  map and npz, then a SILC node's update, state and table files) for the largest layer;
  baseline the 100 ms target.

:func:`measure` with ``split=True`` (``--raw --split``) runs the voxelizer and SILC on another
host, over a veth link between two network namespaces (``bench/bench_hosts.py``).
"""

import json
import os
from pathlib import Path
import sys
import tempfile
import time

from benchlib import constant_job, cpu_seconds, emit, RosPeer
import numpy as np


def measure(split: bool = False) -> dict:
    """Return the four measurements; with ``split`` the nodes run across a veth link."""
    from rclpy.serialization import serialize_message

    from pbf_core.geometry import half_ellipsoid
    from pbf_core.scanpath import part_grid, ScanParams
    from pbf_interfaces.msg import LayerDone, LayerJob, MeltPoolFrame, PowerTable, VoxelMap
    from pbf_tools.conversions import frame_msg
    from pbf_tools.qos import LATCHED_QOS, STREAM_QOS

    part = half_ellipsoid()
    scan = ScanParams(voxel_size=0.5)
    grid = part_grid(part, 0.5, 1.0)
    layers = [part.largest_layer()] + [1, 2, 3, 4]
    net = handle = None
    if split:
        from pbf_tools import netns
        from pbf_tools.hosts import split_fastdds_profiles
        net = netns.SplitNetwork(f'b{os.getpid() % 10 ** 6}').create()
        net.set_loss(0)
        profile = Path(tempfile.mkdtemp(prefix='bench_hosts_')) / 'fastdds_profiles.xml'
        profile.write_text(split_fastdds_profiles([h.address for h in net.hosts.values()]))
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)   # read once a process
        handle = net.enter('machine')
    peer = RosPeer('bench_vox_', 'bench_voxelizer', 'SUBNET' if split else 'LOCALHOST')
    node, ex, tmp, group = peer.node, peer.executor, peer.tmp, peer.group

    def on_host(cmd):
        return net.command('controller', cmd) if net is not None else cmd
    maps = {}
    node.create_subscription(VoxelMap, '/pbf/voxel_map', lambda m: maps.update({m.layer: m}),
                             LATCHED_QOS)
    tables = {}
    node.create_subscription(PowerTable, '/pbf/power_table',
                             lambda m: tables.update({m.layer: time.perf_counter()}),
                             LATCHED_QOS)
    pub_job = node.create_publisher(LayerJob, '/pbf/job', LATCHED_QOS)
    pub_frame = node.create_publisher(MeltPoolFrame, '/pbf/melt_pool', STREAM_QOS)
    pub_done = node.create_publisher(LayerDone, '/pbf/layer_done', LATCHED_QOS)
    rng = np.random.default_rng(0)
    try:
        proc = group.start('voxelizer', on_host([
            'ros2', 'run', 'pbf_voxelizer', 'voxelizer_node', '--ros-args', '-p',
            f'output_dir:={tmp / "layers"}']))
        group.start('silc', on_host(['ros2', 'run', 'pbf_silc', 'silc_node', '--ros-args',
                                     '-p', f'state_dir:={tmp / "silc"}', '-p',
                                     'start_layer:=0']))
        deadline = time.monotonic() + 60
        while (pub_frame.get_subscription_count() < 1 or pub_job.get_subscription_count() < 1
               or node.count_publishers('/pbf/power_table') < 1):
            ex.spin_once(timeout_sec=0.1)
            if time.monotonic() > deadline or proc.popen.poll() is not None:
                raise SystemExit('voxelizer did not subscribe')
        total_frames = 0
        busy = 0.0
        cpu = 0.0
        latency = to_table = None
        for layer in layers:
            plan, job = constant_job(part, grid, layer, scan, tmp)
            sha = job.sha256
            job.job_data = Path(job.job_path).read_bytes()   # the other host has no file
            pub_job.publish(job)
            frames = [serialize_message(frame_msg(
                layer, k, (rng.random((64, 64)) * 120).astype(np.uint8)))
                for k in range(plan.num_samples)]
            # The job must be read before the clock starts: wait until its log line.
            log = tmp / 'logs' / 'voxelizer.log'
            t_wait = time.monotonic() + 30
            while f'layer {layer}: expecting' not in log.read_text():
                ex.spin_once(timeout_sec=0.05)
                if time.monotonic() > t_wait:
                    raise SystemExit(f'voxelizer did not read the job of layer {layer}')
            paced = layer == layers[0]
            cpu0 = cpu_seconds(proc.popen.pid)
            t0 = time.perf_counter()
            for k, raw in enumerate(frames):
                if paced:
                    # The latency layer runs at the camera's 2 kHz, as on the machine, so that
                    # LayerDone -> map measures the layer end, not a backlog of queued frames.
                    while time.perf_counter() < t0 + k / 2000.0:
                        pass
                pub_frame.publish(raw)
            t_done = time.perf_counter()
            pub_done.publish(LayerDone(layer=layer, samples_sent=plan.num_samples,
                                       job_sha256=sha))
            t_wait = time.monotonic() + 120
            while layer not in maps:
                ex.spin_once(timeout_sec=0.01)
                if time.monotonic() > t_wait:
                    raise SystemExit(f'no map for layer {layer}')
            t1 = time.perf_counter()
            m = maps[layer]
            if m.samples_received != m.samples_expected:
                raise SystemExit(f'layer {layer}: lost frames: {m.samples_received} of '
                                 f'{m.samples_expected}')
            if paced:
                latency = t1 - t_done
                while layer + 1 not in tables:
                    ex.spin_once(timeout_sec=0.01)
                    if time.monotonic() > t_wait:
                        raise SystemExit(f'no power table after layer {layer}')
                to_table = tables[layer + 1] - t_done
            if not paced:
                busy += t1 - t0
                total_frames += plan.num_samples
                cpu += cpu_seconds(proc.popen.pid) - cpu0
        return {'fps': total_frames / busy, 'cpu_per_1000': cpu / total_frames * 1000,
                'layer_end_ms': 1e3 * latency, 'to_table_ms': 1e3 * to_table}
    finally:
        peer.close()
        if handle is not None:
            netns.leave(handle)
        if net is not None:
            net.destroy()


def main() -> None:
    """Print the four measurements on one host (``--raw [--split]``: :func:`measure`'s dict)."""
    if '--raw' in sys.argv:
        print(json.dumps(measure(split='--split' in sys.argv)), flush=True)
        return
    r = measure()
    emit('voxelizer_node_fps', round(r['fps']), 'frames/s', 2000, round(r['fps'] / 2000, 2))
    emit('voxelizer_node_cpu_per_1000_frames', round(r['cpu_per_1000'], 4), 's', 0.5,
         round(r['cpu_per_1000'] / 0.5, 3))
    emit('voxelizer_layer_end_ms', round(r['layer_end_ms'], 1), 'ms', 100.0,
         round(r['layer_end_ms'] / 100.0, 3))
    emit('layer_end_to_power_table_ms', round(r['to_table_ms'], 1), 'ms', 100.0,
         round(r['to_table_ms'] / 100.0, 3))


if __name__ == '__main__':
    sys.exit(main())
