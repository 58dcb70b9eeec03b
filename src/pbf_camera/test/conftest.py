# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Fixtures of the camera tests: private rclpy contexts, job files, sim-plant frames.

``PYLON_CAMEMU`` is set here, before any test imports pypylon's transport layer, so the
pylon tests run against pylon's camera emulation (two emulated devices, no hardware).
"""

import multiprocessing
import os

os.environ.setdefault('PYLON_CAMEMU', '2')

# flake8 (the lint tests) checks files in a multiprocessing pool. Forked from a process in
# which the camera tests have run (pylon's camera emulation, rclpy), its workers segfault in
# garbage collection and the pool respawns them for ever: a CI run hung so, and the camera
# tests followed by any flake8 test in one pytest process crashed 3 times in 3 here. Workers
# started fresh ('spawn') inherit none of it: 3 passes in 3.
# This conftest is loaded whenever the camera tests are collected, so it covers both the
# workspace run (`make test`, every package in one process) and `colcon test`.
multiprocessing.set_start_method('spawn', force=True)

from contextlib import closing, ExitStack  # noqa: E402, I100
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import List  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from pbf_core import jobfile, plant  # noqa: E402
from pbf_core.geometry import make_part  # noqa: E402
from pbf_core.render import FrameRenderer  # noqa: E402
from pbf_core.scanpath import part_grid, plan_layer, ScanParams  # noqa: E402
from pbf_interfaces.msg import LayerDone, LayerJob, MeltPoolFrame  # noqa: E402
from pbf_interfaces.msg import PowerTable, VoxelMap  # noqa: E402
from pbf_tools import qos  # noqa: E402
from pbf_tools.conversions import grid_to_msg  # noqa: E402
from pbf_tools.testing import private_domain, RosHarness  # noqa: E402
import pytest  # noqa: E402

PLANT = plant.PlantConfig(mesh_size=0.2, window_layers=4)
"""A cheap plant (the sim plant node's parameters mesh_size 0.2, window_layers 4)."""


class Ros(RosHarness):
    """A private context on its own domain, an executor, and a peer that feeds and watches."""

    close_reversed = True

    def __init__(self, domain_id: int) -> None:
        super().__init__(domain_id, 'camera_test_peer', spin_timeout=20.0, spin_period=0.02)
        self.frames: List[MeltPoolFrame] = []
        self.dones: List[LayerDone] = []
        self.maps: List[VoxelMap] = []
        self.tables: List[PowerTable] = []
        self.job_pub = self.peer.create_publisher(LayerJob, 'pbf/job', qos.LATCHED_QOS)
        self.peer.create_subscription(MeltPoolFrame, 'pbf/melt_pool', self.frames.append,
                                      qos.STREAM_QOS)
        self.peer.create_subscription(LayerDone, 'pbf/layer_done', self.dones.append,
                                      qos.LATCHED_SUB_QOS)
        self.peer.create_subscription(VoxelMap, 'pbf/voxel_map', self.maps.append,
                                      qos.LATCHED_SUB_QOS)
        self.peer.create_subscription(PowerTable, 'pbf/power_table', self.tables.append,
                                      qos.LATCHED_SUB_QOS)

    def wait_matched(self, camera, frame_subscribers: int, timeout: float = 10.0) -> None:
        """Wait until the camera's frame publisher sees its subscribers and the job reaches it."""
        assert self.spin_until(
            lambda: camera.frame_pub.get_subscription_count() >= frame_subscribers
            and self.job_pub.get_subscription_count() >= 1, timeout), 'discovery timed out'

    def frames_of(self, layer: int) -> List[MeltPoolFrame]:
        return [f for f in self.frames if f.layer == layer]

    def done_of(self, layer: int, timeout: float = 20.0) -> LayerDone:
        assert self.spin_until(lambda: any(d.layer == layer for d in self.dones), timeout), \
            f'no LayerDone for layer {layer}'
        return [d for d in self.dones if d.layer == layer][0]


@pytest.fixture
def ros_factory(monkeypatch):
    """Return ``make()`` -> a new :class:`Ros` on a domain of its own (all closed after)."""
    with ExitStack() as stack:

        def make() -> Ros:
            lock = stack.enter_context(private_domain(monkeypatch))
            return stack.enter_context(closing(Ros(lock.domain_id)))

        yield make


@pytest.fixture
def ros(ros_factory):
    return ros_factory()


@dataclass
class Layer:
    """A planned layer: its job file and the LayerJob that announces it."""

    msg: LayerJob
    job: jobfile.ScanJob
    path: Path


@pytest.fixture
def make_layer(tmp_path):
    """Return ``make(layer)`` -> the prism's :class:`Layer` (as ``pbf plan`` writes it)."""
    part = make_part('prism', layer_thickness=0.04)
    scan = ScanParams(voxel_size=0.5)
    grid = part_grid(part, scan.voxel_size, scan.grid_margin)

    def make(layer: int = 0) -> Layer:
        plan = plan_layer(part, layer, scan, grid)
        job = jobfile.build_job(plan, np.full(grid.num_voxels, 250.0), lookup='forward',
                                nominal_power=250.0, min_power=150.0, max_power=350.0)
        path = tmp_path / 'jobs' / f'scan_{layer}.xml'
        path.parent.mkdir(exist_ok=True)
        sha = jobfile.save_job(job, path)
        msg = LayerJob(layer=layer, job_path=str(path), sha256=sha,
                       num_samples=plan.num_samples, sample_rate=scan.sample_rate,
                       grid=grid_to_msg(grid))
        return Layer(msg, job, path)

    make.part = part
    return make


def simulate(layer: Layer, part, seed: int = 0) -> plant.LayerResult:
    """Return the sim plant node's frames of ``layer`` (cheap plant, default noise, seed)."""
    state = plant.new_build(part, PLANT)
    job = jobfile.read_job(layer.path.read_bytes(), strict=True, power_range=(0.0, 400.0))
    rng = np.random.default_rng([seed, int(layer.msg.layer)])
    return plant.simulate_layer(job, state, PLANT, rng, FrameRenderer(PLANT.render))


def write_folder(result: plant.LayerResult, folder: Path, csv: bool = True) -> Path:
    """Write a layer's frames as PNG files (and x, y, power as frames.csv)."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, image in enumerate(result.frames):
        cv2.imwrite(str(folder / f'frame_{k:06d}.png'), image)
    if csv:
        rows = ['file,x,y,power'] + [
            f'frame_{k:06d}.png,{float(result.positions[k + 1, 0])!r},'
            f'{float(result.positions[k + 1, 1])!r},'
            f'{float(result.powers[k])!r}' for k in range(result.num_samples)]
        (folder / 'frames.csv').write_text('\n'.join(rows) + '\n')
    return folder


@pytest.fixture
def sim():
    return simulate


@pytest.fixture
def folder_writer():
    return write_folder
