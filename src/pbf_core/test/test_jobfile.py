"""Tests of pbf_core.jobfile: SCAN XML writer, reader, sampling and atomic writes."""

import hashlib
import os
import pathlib

import numpy as np
from pbf_core import geometry, jobfile, operators, scanpath
import pytest

FIXTURE = (pathlib.Path(__file__).resolve().parents[3].parent / 'shared' / 'fixtures'
           / 'scan_xml' / 'third_party_scan_1.xml')
if not FIXTURE.exists():  # the repository may be checked out elsewhere
    FIXTURE = pathlib.Path('/work/shared/fixtures/scan_xml/third_party_scan_1.xml')


@pytest.fixture(scope='module')
def plans():
    ell = geometry.half_ellipsoid()
    pri = geometry.prism()
    return {'half_ellipsoid': scanpath.plan_layer(ell, 0),
            'ellipsoid_3': scanpath.plan_layer(ell, 3),
            'prism': scanpath.plan_layer(pri, 0),
            'prism_restart': scanpath.plan_layer(pri, 0, scanpath.ScanParams(sampling='restart')),
            'contours': scanpath.plan_layer(ell, 10, scanpath.ScanParams(num_contours=2))}


def _table(plan, seed=0, quantised=True):
    rng = np.random.default_rng(seed)
    table = rng.uniform(180.0, 320.0, plan.num_voxels)
    if quantised:
        table = np.round(table * 10) / 10
    table[rng.random(plan.num_voxels) < 0.2] = np.nan
    return table


@pytest.mark.parametrize('name', ['half_ellipsoid', 'prism', 'contours'])
def test_round_trip_is_exact(plans, name, tmp_path):
    plan = plans[name]
    job = jobfile.build_job(plan, _table(plan))
    path = tmp_path / 'scan_0.xml'
    sha = jobfile.save_job(job, path)
    assert sha == hashlib.sha256(path.read_bytes()).hexdigest()
    back = jobfile.read_job(path)
    assert back.problems == []
    assert back.layer_num == plan.layer and back.layer_thickness == plan.layer_thickness
    a, b = job.segments(), back.segments()
    np.testing.assert_array_equal(a.starts, b.starts)
    np.testing.assert_array_equal(a.ends, b.ends)
    np.testing.assert_array_equal(a.power, b.power)
    np.testing.assert_array_equal(a.velocity, b.velocity)
    assert a.styles == b.styles
    assert [p.kind for p in job.paths] == [p.kind for p in back.paths]
    assert back.segment_styles == job.segment_styles
    assert back.velocity_profiles == job.velocity_profiles


@pytest.mark.parametrize('name', ['half_ellipsoid', 'ellipsoid_3', 'prism', 'prism_restart'])
@pytest.mark.parametrize('lookup', ['backward', 'forward'])
def test_segment_power_equals_p_times_us(plans, name, lookup):
    plan = plans[name]
    table = _table(plan, seed=1)
    job = jobfile.read_job(jobfile.render_job(jobfile.build_job(plan, table, lookup=lookup,
                                                                nominal_power=250.0)))
    js = jobfile.job_samples(job, plan.params.sample_rate, plan.params.sampling)
    assert js.num_samples == plan.num_samples
    np.testing.assert_allclose(js.positions, plan.positions, atol=1e-9)
    p = operators.lookup_operator(plan.sample_sets, plan.num_samples, mode=lookup)
    u_t = p @ np.where(np.isnan(table), 250.0, table)
    np.testing.assert_array_equal(js.power, u_t)


def test_powers_are_quantised_to_resolution(plans):
    plan = plans['half_ellipsoid']
    table = _table(plan, seed=2, quantised=False)
    job = jobfile.read_job(jobfile.render_job(jobfile.build_job(plan, table)))
    js = jobfile.job_samples(job)
    u_t = operators.lookup_operator(plan.sample_sets, plan.num_samples) @ np.where(
        np.isnan(table), 250.0, table)
    assert np.abs(js.power - u_t).max() <= 0.05 + 1e-9
    np.testing.assert_allclose(js.power * 10, np.round(js.power * 10), atol=1e-9)
    marks = [s for s in job.segment_styles.values() if s.style_id != jobfile.JUMP_STYLE]
    assert len({s.power for s in marks}) == len(marks)  # one style per distinct level
    assert job.segment_styles['jump'].power == 0.0


def test_splits_are_at_samples_and_mark_length_equals_hatch_length(plans):
    plan = plans['half_ellipsoid']
    job = jobfile.build_job(plan, _table(plan, seed=3))
    seg = job.segments()
    summary = jobfile.job_summary(job)
    assert summary['mark_length_mm'] == pytest.approx(plan.hatch_length, abs=1e-9)
    assert summary['num_samples'] == plan.num_samples
    assert summary['num_jumps'] == len(plan.vectors.starts) - 1
    marks = ~seg.jump
    assert summary['num_marks'] == int(marks.sum()) > len(plan.vectors.starts)
    vector_starts = {tuple(p) for p in plan.vectors.starts}
    samples = {tuple(p) for p in plan.positions}
    inner = [tuple(p) for p in seg.starts[marks] if tuple(p) not in vector_starts]
    assert inner and all(p in samples for p in inner)
    assert job.velocity_profiles['mark'].velocity == 800.0
    assert job.velocity_profiles['jump'].velocity == 2000.0
    assert {job.segment_styles[s].velocity_profile_id for s in seg.styles} == {'mark', 'jump'}


def test_nan_is_nominal_and_bad_tables_are_refused(plans):
    plan = plans['prism']
    job = jobfile.build_job(plan, np.full(plan.num_voxels, np.nan), nominal_power=240.0)
    assert set(jobfile.job_samples(job).power.tolist()) == {240.0}
    with pytest.raises(ValueError, match='outside'):
        jobfile.build_job(plan, np.full(plan.num_voxels, np.inf))
    with pytest.raises(ValueError, match='outside'):
        jobfile.build_job(plan, np.full(plan.num_voxels, 390.0), max_power=300.0)
    with pytest.raises(ValueError, match='entries'):
        jobfile.build_job(plan, np.full(plan.num_voxels + 1, 250.0))
    with pytest.raises(ValueError, match='lookup'):
        jobfile.build_job(plan, np.full(plan.num_voxels, 250.0), lookup='nearest')


def test_strict_reader_rejects_the_third_party_fixture():
    with pytest.raises(jobfile.JobFileError) as info:
        jobfile.read_job(FIXTURE)
    msg = str(info.value)
    assert 'line 1455: <Path> holds 5 paths' in msg
    assert "<SegStyle> '1' names no SegmentStyle" in msg
    assert 'NumSegments> says 196 but the path has 391 Segment elements' in msg
    elements = {p.element for p in info.value.problems}
    assert {'Path', 'SegStyle', 'NumSegments', 'Power', 'VelocityProfileID'} <= elements
    assert all(p.line for p in info.value.problems)


def test_lenient_reader_reports_five_paths():
    job = jobfile.read_job(FIXTURE, strict=False)
    assert [p.kind for p in job.paths] == ['contour'] * 4 + ['hatch']
    assert [len(p.ends) for p in job.paths] == [4, 4, 4, 4, 391]
    assert [p.num_segments for p in job.paths] == [4, 4, 4, 4, 196]
    assert job.paths[0].ends[0].tolist() == [-34.08, 54.5499]
    assert job.paths[4].ends[-1].tolist() == [-23.3867, 54.2299]
    assert job.layer_num == 1 and job.layer_thickness == 0.05
    texts = [str(p) for p in job.problems]
    assert any('holds 5 paths' in t for t in texts)
    assert any('contour does not close' in t for t in texts)
    summary = jobfile.job_summary(job)
    assert summary['num_paths'] == 5 and summary['num_segments'] == 407
    assert summary['power_min'] is None and summary['num_samples'] is None
    assert summary['problems'] == texts


def _own_file(plans):
    plan = plans['prism']
    return jobfile.render_job(jobfile.build_job(plan, np.full(plan.num_voxels, 250.0)))


def test_strict_reader_rejects_each_defect(plans):
    good = _own_file(plans).decode()
    assert jobfile.read_job(good.encode()).problems == []
    first_end = good.index('        <End>')
    no_end = good[:first_end] + good[good.index('</End>', first_end) + 7:]
    cases = {
        'has no End': no_end,
        'names no SegmentStyle': good.replace('<SegStyle>p250.0</SegStyle>',
                                              '<SegStyle>p999</SegStyle>', 1),
        'NumSegments> says': good.replace('<NumSegments>', '<NumSegments>1', 1),
        'outside the laser range': good.replace('<Power>250.0</Power>', '<Power>450</Power>'),
        'holds 2 paths': good.replace('    </Path>\n    <Path>\n', '', 1)
        if '    </Path>\n    <Path>\n' in good else good.replace(
            '      <Type>hatch</Type>', '      <Type>hatch</Type>\n      <Type>hatch</Type>', 1),
    }
    for expected, text in cases.items():
        with pytest.raises(jobfile.JobFileError, match=expected) as info:
            jobfile.read_job(text.encode())
        assert 'line ' in str(info.value)
        lenient = jobfile.read_job(text.encode(), strict=False)
        assert any(expected in str(p) for p in lenient.problems)


def test_reader_does_not_expand_entities(tmp_path):
    secret = tmp_path / 'secret.txt'
    secret.write_text('TOPSECRET')
    doc = (f'<?xml version="1.0"?>\n<!DOCTYPE Layer [<!ENTITY x SYSTEM "file://{secret}">]>\n'
           '<Layer><Header><AmericaMakesSchemaVersion>&x;</AmericaMakesSchemaVersion>'
           '<LayerNum>0</LayerNum><LayerThickness>0.04</LayerThickness></Header>'
           '<VelocityProfileList/><SegmentStyleList/><TrajectoryList/></Layer>')
    with pytest.raises(jobfile.JobFileError, match='DOCTYPE'):
        jobfile.read_job(doc.encode())
    job = jobfile.read_job(doc.encode(), strict=False)
    assert 'TOPSECRET' not in job.schema_version
    with pytest.raises(jobfile.JobFileError, match='not well-formed'):
        jobfile.read_job(b'<Layer><Header></Layer>')


def test_crash_while_writing_leaves_old_file(plans, tmp_path, monkeypatch):
    path = tmp_path / 'scan_0.xml'
    old_sha = jobfile.save_job(jobfile.build_job(plans['prism'],
                                                 np.full(plans['prism'].num_voxels, 250.0)),
                               path)
    old = path.read_bytes()
    real_write = os.write

    def failing_write(fd, data):
        real_write(fd, bytes(data[:len(data) // 2]))  # partial output, then the crash
        raise OSError('disk full (simulated)')

    monkeypatch.setattr(jobfile.os, 'write', failing_write)
    plan = plans['half_ellipsoid']
    with pytest.raises(OSError, match='simulated'):
        jobfile.write_job(plan, _table(plan), path)
    monkeypatch.undo()
    assert path.read_bytes() == old
    assert hashlib.sha256(old).hexdigest() == old_sha
    assert sorted(os.listdir(tmp_path)) == ['scan_0.xml']  # no temporary left behind
    # A crash before the first write of a new file leaves no file at all.
    monkeypatch.setattr(jobfile.os, 'fsync', lambda fd: (_ for _ in ()).throw(OSError('x')))
    with pytest.raises(OSError):
        jobfile.write_job(plan, _table(plan), tmp_path / 'scan_1.xml')
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ['scan_0.xml']
    # And a successful write replaces the file completely.
    new_sha = jobfile.write_job(plan, _table(plan), path)
    assert jobfile.read_job(path).problems == [] and new_sha != old_sha


def test_jump_style_is_valid_whatever_the_laser_range(plans):
    # A machine whose laser runs 150-350 W still runs jumps: their style is 0 W (laser off).
    good = _own_file(plans)
    job = jobfile.read_job(good, power_range=(150.0, 350.0))
    assert job.segment_styles[jobfile.JUMP_STYLE].power == 0.0
    too_low = good.decode().replace('<Power>250.0</Power>', '<Power>100.0</Power>')
    with pytest.raises(jobfile.JobFileError, match='outside the laser range'):
        jobfile.read_job(too_low.encode(), power_range=(150.0, 350.0))


def test_delays_are_written_read_and_checked(plans, tmp_path):
    plan = plans['prism']
    job = jobfile.build_job(plan, _table(plan))
    assert all(getattr(vp, name) == jobfile.DEFAULT_DELAYS[name]
               for vp in job.velocity_profiles.values() for name in jobfile.DELAY_FIELDS)
    job = jobfile.build_job(plan, _table(plan), delays={'jump_delay': 310.0, 'mark_delay': 0})
    path = tmp_path / 'scan_0.xml'
    jobfile.save_job(job, path)
    text = path.read_text()
    # ALSAM element order: LaserOnDelay, LaserOffDelay, JumpDelay, MarkDelay, PolygonDelay
    assert ('<LaserOffDelay>100.0</LaserOffDelay>\n      <JumpDelay>310.0</JumpDelay>\n'
            '      <MarkDelay>0.0</MarkDelay>') in text
    seg = jobfile.read_job(path).segments()
    assert np.all(seg.delay('jump_delay') == 310.0) and np.all(seg.delay('mark_delay') == 0.0)
    assert np.all(seg.delay('laser_on_delay') == jobfile.DEFAULT_DELAYS['laser_on_delay'])
    with pytest.raises(ValueError, match='unknown delays'):
        jobfile.build_job(plan, _table(plan), delays={'jump_dly': 1.0})
    with pytest.raises(ValueError, match='mark_delay must be a finite delay >= 0'):
        jobfile.build_job(plan, _table(plan), delays={'mark_delay': -1.0})
    bad = tmp_path / 'bad.xml'
    bad.write_text(text.replace('<JumpDelay>310.0</JumpDelay>', '<JumpDelay>-5</JumpDelay>', 1))
    with pytest.raises(jobfile.JobFileError, match='JumpDelay -5.0 < 0 us'):
        jobfile.read_job(bad)


def test_fixture_without_jump_delay_reads_as_zero():
    job = jobfile.read_job(FIXTURE, strict=False)
    profiles = list(job.velocity_profiles.values())
    assert profiles and all(p.jump_delay == 0.0 and p.laser_on_delay == 500.0 for p in profiles)
