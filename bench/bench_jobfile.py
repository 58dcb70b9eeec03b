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
import json
import math
import os
import tempfile
import time

from lxml import etree

import numpy as np

from pbf_core import geometry, jobfile, scanpath


def best_of(func, repeats):
    """Return the smallest wall time [s] of ``repeats`` calls."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        func()
        best = min(best, time.perf_counter() - t0)
    return best


def emit(name, value, unit, baseline, ratio):
    """Print one JSON line."""
    print(json.dumps({'name': name, 'value': round(value, 3), 'unit': unit,
                      'baseline': round(baseline, 3), 'ratio': round(ratio, 2)}))


def naive_render(job):
    """Build the same document by appending every element as its own string."""
    s = ''
    s += '<?xml version="1.0" encoding="UTF-8"?>\n'
    s += '<Layer>\n'
    s += '  <Header>\n'
    s += '    <AmericaMakesSchemaVersion>' + job.schema_version + '</AmericaMakesSchemaVersion>\n'
    s += '    <LayerNum>' + str(job.layer_num) + '</LayerNum>\n'
    s += '    <LayerThickness>' + str(float(job.layer_thickness)) + '</LayerThickness>\n'
    s += '    <DosingFactor>' + str(float(job.dosing_factor)) + '</DosingFactor>\n'
    s += '  </Header>\n'
    s += '  <VelocityProfileList>\n'
    for vp in job.velocity_profiles.values():
        s += '    <VelocityProfile>\n'
        s += '      <ID>' + vp.profile_id + '</ID>\n'
        s += '      <Velocity>' + str(float(vp.velocity)) + '</Velocity>\n'
        s += '      <Mode>' + vp.mode + '</Mode>\n'
        s += '      <LaserOnDelay>' + str(float(vp.laser_on_delay)) + '</LaserOnDelay>\n'
        s += '      <LaserOffDelay>' + str(float(vp.laser_off_delay)) + '</LaserOffDelay>\n'
        s += '      <JumpDelay>' + str(float(vp.jump_delay)) + '</JumpDelay>\n'
        s += '      <MarkDelay>' + str(float(vp.mark_delay)) + '</MarkDelay>\n'
        s += '      <PolygonDelay>' + str(float(vp.polygon_delay)) + '</PolygonDelay>\n'
        s += '    </VelocityProfile>\n'
    s += '  </VelocityProfileList>\n'
    s += '  <SegmentStyleList>\n'
    for st in job.segment_styles.values():
        s += '    <SegmentStyle>\n'
        s += '      <ID>' + st.style_id + '</ID>\n'
        s += '      <VelocityProfileID>' + st.velocity_profile_id + '</VelocityProfileID>\n'
        s += '      <LaserMode>' + st.laser_mode + '</LaserMode>\n'
        s += '      <Traveler>\n'
        s += '        <ID>' + st.traveler_id + '</ID>\n'
        s += '        <SyncDelay>' + str(float(st.sync_delay)) + '</SyncDelay>\n'
        s += '        <Power>' + str(float(st.power)) + '</Power>\n'
        s += '        <SpotSize>' + str(float(st.spot_size)) + '</SpotSize>\n'
        s += '      </Traveler>\n'
        s += '    </SegmentStyle>\n'
    s += '  </SegmentStyleList>\n'
    s += '  <TrajectoryList>\n'
    s += '    <Trajectory>\n'
    s += '      <TrajectoryID>0</TrajectoryID>\n'
    s += '      <PathProcessingMode>sequential</PathProcessingMode>\n'
    for p in job.paths:
        s += '    <Path>\n'
        s += '      <Type>' + p.kind + '</Type>\n'
        s += '      <Tag>' + p.tag + '</Tag>\n'
        s += '      <NumSegments>' + str(len(p.ends)) + '</NumSegments>\n'
        s += '      <SkyWritingMode>' + p.skywriting_mode + '</SkyWritingMode>\n'
        s += '      <Start>\n'
        s += '        <X>' + str(float(p.start[0])) + '</X>\n'
        s += '        <Y>' + str(float(p.start[1])) + '</Y>\n'
        s += '      </Start>\n'
        for i in range(len(p.ends)):
            s += '      <Segment>\n'
            s += '        <SegmentID>' + str(p.segment_ids[i]) + '</SegmentID>\n'
            s += '        <SegStyle>' + p.styles[i] + '</SegStyle>\n'
            s += '        <End>\n'
            s += '          <X>' + str(float(p.ends[i, 0])) + '</X>\n'
            s += '          <Y>' + str(float(p.ends[i, 1])) + '</Y>\n'
            s += '        </End>\n'
            s += '      </Segment>\n'
        s += '    </Path>\n'
    s += '    </Trajectory>\n'
    s += '  </TrajectoryList>\n'
    s += '</Layer>\n'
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
