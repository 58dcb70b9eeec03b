# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Benchmark of scan planning and SCAN XML job writing.

Prints JSON lines ``{"name", "value", "unit", "baseline", "ratio"}``; every baseline is
measured in the same command, on the half ellipsoid's largest section (layer 0; 0.1 mm
hatch, 800 mm/s, 2 kHz, 1 mm voxels, a random per-voxel power table):

* ``jobfile_render_ms``: :func:`pbf_core.jobfile.render_job` against a naive per-element
  string build (``s += ...`` for every element, ``str()`` of every number) of the same
  segments, which is checked to give the same bytes. ``ratio`` = baseline / value.
* ``jobfile_plan_write_ms``: ``plan_layer`` + ``build_job`` + ``render_job`` + atomic,
  fsync'd write (what the bridge does per layer), against the same with the naive build.
  Target: well under 100 ms. ``ratio`` = baseline / value.
* ``jobfile_read_strict_ms``: strict :func:`read_job` of that file, against a bare
  ``lxml.etree.fromstring`` of the same bytes (parse only, no checks); ``ratio`` =
  baseline / value (below 1: the price of the checks).

Run: ``PYTHONPATH=src/pbf_core python bench/bench_jobfile.py [--repeats N]``.
"""

import argparse
import os
import tempfile

from benchlib import best_of, emit
from lxml import etree

import numpy as np

from pbf_core import geometry, jobfile, scanpath


def naive_render(job):
    """Build the same document by appending every element as its own string."""
    def leaf(depth, tag, value):
        return '  ' * depth + '<' + tag + '>' + str(value) + '</' + tag + '>\n'

    s = '<?xml version="1.0" encoding="UTF-8"?>\n<Layer>\n  <Header>\n'
    for tag, value in (('AmericaMakesSchemaVersion', job.schema_version),
                       ('LayerNum', job.layer_num),
                       ('LayerThickness', float(job.layer_thickness)),
                       ('DosingFactor', float(job.dosing_factor))):
        s += leaf(2, tag, value)
    s += '  </Header>\n  <VelocityProfileList>\n'
    for vp in job.velocity_profiles.values():
        s += '    <VelocityProfile>\n'
        s += leaf(3, 'ID', vp.profile_id) + leaf(3, 'Velocity', float(vp.velocity))
        s += leaf(3, 'Mode', vp.mode)
        for tag, value in (('LaserOnDelay', vp.laser_on_delay),
                           ('LaserOffDelay', vp.laser_off_delay), ('JumpDelay', vp.jump_delay),
                           ('MarkDelay', vp.mark_delay), ('PolygonDelay', vp.polygon_delay)):
            s += leaf(3, tag, float(value))
        s += '    </VelocityProfile>\n'
    s += '  </VelocityProfileList>\n  <SegmentStyleList>\n'
    for st in job.segment_styles.values():
        s += '    <SegmentStyle>\n' + leaf(3, 'ID', st.style_id)
        s += leaf(3, 'VelocityProfileID', st.velocity_profile_id)
        s += leaf(3, 'LaserMode', st.laser_mode) + '      <Traveler>\n'
        s += leaf(4, 'ID', st.traveler_id)
        for tag, value in (('SyncDelay', st.sync_delay), ('Power', st.power),
                           ('SpotSize', st.spot_size)):
            s += leaf(4, tag, float(value))
        s += '      </Traveler>\n    </SegmentStyle>\n'
    s += '  </SegmentStyleList>\n  <TrajectoryList>\n    <Trajectory>\n'
    s += leaf(3, 'TrajectoryID', 0) + leaf(3, 'PathProcessingMode', 'sequential')
    for p in job.paths:
        s += '    <Path>\n' + leaf(3, 'Type', p.kind) + leaf(3, 'Tag', p.tag)
        s += leaf(3, 'NumSegments', len(p.ends)) + leaf(3, 'SkyWritingMode', p.skywriting_mode)
        s += '      <Start>\n' + leaf(4, 'X', float(p.start[0])) + leaf(4, 'Y', float(p.start[1]))
        s += '      </Start>\n'
        for i in range(len(p.ends)):
            s += '      <Segment>\n' + leaf(4, 'SegmentID', p.segment_ids[i])
            s += leaf(4, 'SegStyle', p.styles[i]) + '        <End>\n'
            s += leaf(5, 'X', float(p.ends[i, 0])) + leaf(5, 'Y', float(p.ends[i, 1]))
            s += '        </End>\n      </Segment>\n'
        s += '    </Path>\n'
    s += '    </Trajectory>\n  </TrajectoryList>\n</Layer>\n'
    return s.encode('utf-8')


def main():
    """Run the benchmark and print its JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=15)
    args = parser.parse_args()

    part = geometry.half_ellipsoid()
    layer = part.largest_layer()
    params = scanpath.ScanParams()
    plan = scanpath.plan_layer(part, layer, params)  # warm-up (imports PySLM)
    rng = np.random.default_rng(0)
    table = rng.uniform(200.0, 300.0, plan.num_voxels)
    job = jobfile.build_job(plan, table)
    data = jobfile.render_job(job)
    if naive_render(job) != data:
        raise SystemExit('naive build differs from render_job')

    t_render = best_of(lambda: jobfile.render_job(job), args.repeats)
    t_naive = best_of(lambda: naive_render(job), args.repeats)
    emit('jobfile_render_ms', 1e3 * t_render, 'ms', 1e3 * t_naive, t_naive / t_render)

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, 'scan_0.xml')

        def fast():
            p = scanpath.plan_layer(part, layer, params)
            jobfile.save_job(jobfile.build_job(p, table), path)

        def naive():
            p = scanpath.plan_layer(part, layer, params)
            jobfile.atomic_write(path, naive_render(jobfile.build_job(p, table)))

        t_fast = best_of(fast, args.repeats)
        t_slow = best_of(naive, args.repeats)
        emit('jobfile_plan_write_ms', 1e3 * t_fast, 'ms', 1e3 * t_slow, t_slow / t_fast)

        t_read = best_of(lambda: jobfile.read_job(path), args.repeats)
        t_parse = best_of(lambda: etree.fromstring(data), args.repeats)
        emit('jobfile_read_strict_ms', 1e3 * t_read, 'ms', 1e3 * t_parse, t_parse / t_read)


if __name__ == '__main__':
    main()
