# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""The live view's conversions and its layout file (the server itself: tests/test_live_view)."""

import json
import math
from pathlib import Path
import struct

import numpy as np
from pbf_core.grid import VoxelGrid
from pbf_tools import liveview
from pbf_tools.conversions import voxel_map_msg

ROOT = Path(__file__).resolve().parents[3]


def test_the_layout_file_is_the_views_layout():
    assert (ROOT / 'config' / 'foxglove_layout.json').read_text() == liveview.layout_json()


def test_the_layout_shows_what_the_view_serves():
    text = liveview.layout_json()
    layout = json.loads(text)
    assert layout['version'] == 1
    served = {name for name, _ in liveview.GRIDS.values()} | {liveview.REGION_TOPIC}
    named = set()

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == 'topics' and isinstance(value, dict):
                    named.update(value)
                elif isinstance(value, str) and value.startswith('/'):
                    named.add(value.split('.')[0])
                walk(value)
        elif isinstance(node, list):
            for item in node:
                walk(item)
    walk(layout)
    assert served <= named
    ros_topics = named - served
    assert ros_topics == {'/pbf/melt_pool/image_raw', '/pbf/melt_pool/camera_info',
                          '/diagnostics'}


def test_grid_message_is_the_map_in_metres():
    grid = VoxelGrid(origin_x=-1.5, origin_y=2.0, voxel_size=0.5, nx=3, ny=2)
    values = np.array([1.0, 2.0, np.nan, 4.0, 5.0, 6.0])
    msg = voxel_map_msg(3, grid, values, np.array([1, 1, 0, 1, 1, 1]), 5, 5)
    encoded = liveview.grid_message(msg, 'values').encode()   # protobuf (the SDK's)
    # the cells are the map's float32 values as they are, row after row from the origin
    assert encoded.endswith(values.astype('<f4').tobytes())
    assert b'build_plate' in encoded and b'values' in encoded
    # origin and cell size in metres (doubles in foxglove.Pose / Vector2)
    for metres in (-0.0015, 0.0005, float(np.float32(2.0)) * 1e-3):
        assert struct.pack('<d', metres) in encoded, metres


def test_region_record_errors_against_the_reference():
    grid = VoxelGrid(origin_x=0.0, origin_y=0.0, voxel_size=0.5, nx=9, ny=9)
    y = np.full((9, 9), 40.0)
    y[0, :] = y[-1, :] = y[:, 0] = y[:, -1] = 50.0
    msg = voxel_map_msg(7, grid, y.ravel(), np.ones(81, np.uint32), 81, 81)
    r = liveview.region_record(msg, 40.0)
    assert r['layer'] == 7 and r['reference'] == 40.0
    assert math.isclose(r['edge_mean'], 50.0) and math.isclose(r['edge_error'], 25.0)
    assert math.isclose(r['interior_error'], 0.0)
    assert math.isclose(r['all_mean'], y.mean())
    assert liveview.region_record(msg, None)['edge_error'] == 0.0
