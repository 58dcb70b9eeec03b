# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""A gain changed during a build (``ros2 param set /silc gamma``) is used and recorded.

The SILC node runs in this process (no DDS: its map callback is called directly with
synthetic maps, and the test waits for the update it hands to the node's worker). After the
change the next update follows ``u(l+1) = u(l) + gamma e(l)`` with the new gain, and every
``power_<l>.npz`` records the gain that made it, which ``summary.json`` and the report then
show. A stop during an update leaves neither a table nor a saved state of it.
"""

import threading

import numpy as np
from pbf_core import run_files
from pbf_core.grid import VoxelGrid
from pbf_silc.node import SilcNode
from pbf_tools.conversions import voxel_map_msg
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter

pytestmark = pytest.mark.ros  # starts ROS 2 processes or nodes

GRID = VoxelGrid(origin_x=0.0, origin_y=0.0, voxel_size=0.5, nx=12, ny=10)


def layer_map(layer: int):
    """Return a seeded map: a 40 px part with hot edges (+12 px)."""
    rng = np.random.default_rng([3, layer])
    yy, xx = np.mgrid[0:GRID.ny, 0:GRID.nx]
    part = (xx >= 1) & (xx < GRID.nx - 1) & (yy >= 1) & (yy < GRID.ny - 1)
    edge = part & ~((xx >= 2) & (xx < GRID.nx - 2) & (yy >= 2) & (yy < GRID.ny - 2))
    y = 40.0 + 12.0 * edge + rng.normal(0.0, 1.0, part.shape)
    y[~part] = np.nan
    counts = np.where(part, 4, 0)
    return voxel_map_msg(layer, GRID, y.ravel(), counts.ravel(), int(counts.sum()),
                         int(counts.sum()), stamp=None), y.ravel(), part.ravel()


@pytest.fixture
def silc(tmp_path):
    context = Context()
    rclpy.init(context=context)
    node = SilcNode(context=context, parameter_overrides=[
        Parameter('state_dir', value=str(tmp_path / 'state')),
        Parameter('output_dir', value=str(tmp_path / 'layers')),
        Parameter('start_layer', value=1), Parameter('reference', value='40.0')])
    try:
        yield node, tmp_path / 'layers'
    finally:
        node.destroy_node()
        context.try_shutdown()


def test_a_live_gain_change_is_used_and_recorded(silc):
    node, layers = silc
    maps = {}
    for layer in range(4):
        if layer == 2:  # what `ros2 param set /silc gamma 0.25` does, between two maps
            result = node.set_parameters([Parameter('gamma', value=0.25)])[0]
            assert result.successful, result.reason
        msg, y, part = layer_map(layer)
        maps[layer] = (y, part)
        job = node.on_map(msg)
        assert job.wait_finished(10.0) and job.state == 'done'  # the update, in the worker
    files = {layer: run_files.load_power_npz(path)
             for layer, path in run_files.list_power_npz(layers)}
    assert sorted(files) == [1, 2, 3, 4]
    # the table for layer l + 1 comes from map l with the gain live at that map
    assert [files[k].gamma for k in (1, 2, 3, 4)] == [0.2, 0.2, 0.25, 0.25]
    for layer, gamma in ((1, 0.2), (2, 0.25), (3, 0.25)):
        y, part = maps[layer]
        before = files[layer].filled()
        step = files[layer + 1].filled() - before
        np.testing.assert_allclose(step[part], gamma * (40.0 - y[part]), atol=1e-4)
    # a file without the gain reads as NaN
    old = layers / 'old.npz'
    with np.load(run_files.power_npz_path(layers, 1)) as z:
        np.savez(old, **{k: z[k] for k in z.files if k != 'gamma'})
    assert np.isnan(run_files.load_power_npz(old).gamma)


def test_a_stop_during_an_update_leaves_no_table_and_no_state(silc, monkeypatch):
    node, layers = silc
    inside, release = threading.Event(), threading.Event()
    update = node.controller.update

    def slow_update(*args, **kwargs):   # a model build of a law that takes its time
        inside.set()
        release.wait(30.0)
        return update(*args, **kwargs)

    monkeypatch.setattr(node.controller, 'update', slow_update)
    job = node.on_map(layer_map(0)[0])
    assert inside.wait(10.0)
    assert node.stop_work() == ('layer 0 unfinished: its voxel map is in, the next table not '
                                'published')
    release.set()
    assert job.wait_finished(10.0) and job.state == 'done'
    assert run_files.list_power_npz(layers) == []
    assert not any((layers.parent / 'state').iterdir())
