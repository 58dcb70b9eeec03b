# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""The SCAN XML reader on 10^4 mutated files: a job or a one-line error, never anything else.

The seeds are the project's own job (the prism layer the bridge writes) and the third-party
fixture, each cut to its first segments so that a file reads in about a millisecond. Each
hypothesis example mutates both 10 times with 1-3 edits (a byte changed, a span deleted,
duplicated or truncated, a number replaced by NaN, inf, a huge, negative or empty value, a
tag renamed, a style reference broken), so 500 examples (``derandomize=True``) make 10^4
files. The strict read with the laser's range (what the plant runs) must return a job whose
every marked power is within that range, or raise :class:`pbf_core.jobfile.JobFileError`
with a one-line message; the lenient read (the voxelizer's) a job or that error.
"""

import pathlib
import re

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
from pbf_core import jobfile
from pbf_core.geometry import make_part
from pbf_core.scanpath import part_grid, plan_layer, ScanParams
import pytest

FIXTURE = (pathlib.Path(__file__).resolve().parents[3] / '..' / 'shared' / 'fixtures'
           / 'scan_xml' / 'third_party_scan_1.xml')
if not FIXTURE.is_file():
    FIXTURE = pathlib.Path('/work/shared/fixtures/scan_xml/third_party_scan_1.xml')
LIMITS = (0.0, 400.0)
SEGMENTS = 12
PER_SEED = 10

NUMBERS = (b'NaN', b'nan', b'inf', b'-inf', b'-1', b'1e308', b'-1e308', b'', b'abc', b'0',
           b'99999', b'1e-320', b'0x10', b'1,5', b' 7 ')
TAGS = (b'Power', b'Velocity', b'SegStyle', b'NumSegments', b'X', b'Y', b'ID', b'LayerNum',
        b'SegmentStyle', b'Path', b'Type', b'VelocityProfileID', b'Traveler')


def _keep_used(data: bytes, element: bytes, used: set, spare: int = 3) -> bytes:
    """Keep the ``element`` blocks whose ID is in ``used``, and the first ``spare``."""
    seen = []

    def keep(match) -> bytes:
        seen.append(1)
        ident = re.search(rb'<ID>([^<]*)</ID>', match.group(0))
        used_here = ident is not None and ident.group(1).strip() in used
        return match.group(0) if used_here or len(seen) <= spare else b''
    return re.sub(rb'<%s>.*?</%s>\s*' % (element, element), keep, data, flags=re.S)


def cut(data: bytes) -> bytes:
    """Keep the first SEGMENTS segments of every path, and the styles and profiles they use."""
    def path(match) -> bytes:
        body = match.group(0)
        segments = re.findall(rb'<Segment>.*?</Segment>\s*', body, re.S)
        if len(segments) <= SEGMENTS:
            return body
        head = body[:body.index(segments[0])]
        head = re.sub(rb'<NumSegments>\d+</NumSegments>',
                      b'<NumSegments>%d</NumSegments>' % SEGMENTS, head)
        return head + b''.join(segments[:SEGMENTS]) + b'</Path>'
    data = re.sub(rb'<Path>.*?</Path>', path, data, flags=re.S)
    styles = {v.strip() for v in re.findall(rb'<SegStyle>([^<]*)</SegStyle>', data)}
    data = _keep_used(data, b'SegmentStyle', styles)
    profiles = {v.strip() for v in
                re.findall(rb'<VelocityProfileID>([^<]*)</VelocityProfileID>', data)}
    return _keep_used(data, b'VelocityProfile', profiles)


def own_job() -> bytes:
    part = make_part('prism', layer_thickness=0.04)
    grid = part_grid(part, 0.5, 1.0)
    plan = plan_layer(part, 3, ScanParams(), grid)
    job = jobfile.build_job(plan, np.full(grid.num_voxels, 260.0), min_power=150.0,
                            max_power=350.0)
    return cut(jobfile.render_job(job))


SEEDS = {'own': own_job()}
if FIXTURE.is_file():
    SEEDS['third_party'] = cut(FIXTURE.read_bytes())


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """Return ``data`` with 1-3 random edits."""
    for _ in range(int(rng.integers(1, 4))):
        kind = int(rng.integers(0, 8))
        n = len(data)
        if n == 0:
            return data
        i = int(rng.integers(0, n))
        if kind == 0:                                   # one byte changed
            data = data[:i] + bytes([int(rng.integers(0, 256))]) + data[i + 1:]
        elif kind == 1:                                 # a span deleted
            data = data[:i] + data[i + int(rng.integers(1, 60)):]
        elif kind == 2:                                 # a span duplicated
            j = min(n, i + int(rng.integers(1, 200)))
            data = data[:j] + data[i:j] + data[j:]
        elif kind == 3:                                 # truncated
            data = data[:i]
        elif kind in (4, 5):                            # a number replaced
            numbers = list(re.finditer(rb'>(-?[0-9.eE+-]+)<', data))
            if numbers:
                m = numbers[int(rng.integers(0, len(numbers)))]
                value = NUMBERS[int(rng.integers(0, len(NUMBERS)))]
                data = data[:m.start(1)] + value + data[m.end(1):]
        elif kind == 6:                                 # a tag renamed (open and close)
            a, b = (TAGS[int(k)] for k in rng.integers(0, len(TAGS), 2))
            if b'<' + a + b'>' in data:
                data = data.replace(b'<' + a + b'>', b'<' + b + b'>', 1)
        else:                                           # a style reference broken
            data = re.sub(rb'<SegStyle>[^<]*</SegStyle>', b'<SegStyle>no-such</SegStyle>',
                          data, count=int(rng.integers(1, 3)))
    return data


def check(data: bytes) -> None:
    """Check the reader's contract on one file (strict with the laser's range, then lenient)."""
    try:
        job = jobfile.read_job(data, strict=True, power_range=LIMITS)
    except jobfile.JobFileError as exc:
        message = str(exc)
        assert message and '\n' not in message, message
    else:
        seg = job.segments()
        marks = seg.power[~seg.jump]
        assert np.all(np.isfinite(marks)) and np.all((marks >= LIMITS[0]) & (marks <= LIMITS[1]))
        assert np.all(np.isfinite(seg.starts)) and np.all(np.isfinite(seg.ends))
    try:
        job = jobfile.read_job(data, strict=False, power_range=None)
    except jobfile.JobFileError as exc:
        assert '\n' not in str(exc), str(exc)
    else:
        assert all('\n' not in str(p) for p in job.problems)


@pytest.mark.parametrize('name', sorted(SEEDS))
def test_the_seeds_read_cleanly(name):
    job = jobfile.read_job(SEEDS[name], strict=False, power_range=None)
    assert len(job.paths) >= 1 and job.segments().power.size > 0


@settings(max_examples=500, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
@given(seed=st.integers(0, 2 ** 32 - 1))
def test_every_mutated_job_is_a_job_or_a_one_line_error(seed):
    rng = np.random.default_rng(seed)
    for data in SEEDS.values():
        for _ in range(PER_SEED):
            check(mutate(data, rng))
