"""Tests of the run summary, region masks and power files on synthetic run directories.

The expected numbers are computed by hand from the synthetic maps below.
"""

import json
import math
from pathlib import Path

import numpy as np
from pbf_core import regions, run_files, run_summary
from pbf_core.grid import VoxelGrid
from pbf_core.run_config import RunConfig
from pbf_core.voxelize import LayerResult, load_layer_npz, save_layer_npz
import pytest
import yaml

# Grid 14 x 10, part = rectangle ix 1..10, iy 1..8 (80 voxels) plus a tail
# ix 11..12, iy 4..5 (4 voxels): 84 part voxels.
#  edge: the rectangle's ring (32) minus (10, 4), (10, 5) (their right neighbour is the
#        tail) plus the 4 tail voxels = 34;
#  interior (>= 3 from the edge): ix 4..8, iy 4..5 = 10 voxels (ix 8 is 4 steps from
#        (11, 3), outside, now that the tail covers (11, 4));
#  short (hatch along y): rectangle columns have chord 8, tail columns chord 2 <= 8 / 3,
#        so short = the 4 tail voxels;
#  corner (hatch along y, tracks following along +x): the far side is x = 13 voxels (the
#        tail's right face); ten 0.1 mm tracks are 2 voxels, so the centres at x >= 11:
#        the 4 tail voxels again.
GRID = VoxelGrid(-1.0, -2.0, 0.5, 14, 10)
SHAPE = (10, 14)


def part_mask() -> np.ndarray:
    m = np.zeros(SHAPE, dtype=bool)
    m[1:9, 1:11] = True
    m[4:6, 11:13] = True
    return m


def tail_mask() -> np.ndarray:
    m = np.zeros(SHAPE, dtype=bool)
    m[4:6, 11:13] = True
    return m


def edge_mask_by_hand() -> np.ndarray:
    m = np.zeros(SHAPE, dtype=bool)
    m[1, 1:11] = m[8, 1:11] = True
    m[1:9, 1] = m[1:9, 10] = True
    m[4:6, 10] = False
    m |= tail_mask()
    return m


def interior_by_hand() -> np.ndarray:
    m = np.zeros(SHAPE, dtype=bool)
    m[4:6, 4:9] = True
    return m


def layer_map(base: float, edge: float, tail: float) -> np.ndarray:
    """Map: ``base`` on the part, ``edge`` on edge voxels, ``tail`` on the tail."""
    y = np.full(SHAPE, np.nan)
    part = part_mask()
    y[part] = base
    y[edge_mask_by_hand()] = edge
    y[tail_mask()] = tail
    return y


def write_layer(run: Path, layer: int, y: np.ndarray, counts=None, samples=(100, 100)):
    part = np.isfinite(y)
    if counts is None:
        counts = np.where(part, 2, 0).astype(np.uint32)
    res = LayerResult(layer=layer, feature='area', unit='px', y_t=np.zeros(4),
                      y_s=y.ravel(), counts=np.asarray(counts).ravel(),
                      planned=np.asarray(counts).ravel(), samples_received=samples[0],
                      samples_expected=samples[1], grid=GRID)
    save_layer_npz(res, run / 'layers')


def make_run(tmp_path: Path, name: str = 'run', params=None) -> Path:
    """Four layers, control from layer 2, reference 40, nominal 250 W.

    layer 0, 1: interior 40, edge 50, tail 70 (no power file, nominal);
    layer 2: 40, edge 43, tail 50 (power file: edge 230 W, rest NaN = nominal);
    layer 3: 41 everywhere (power file: edge 220 W, tail 210 W, rest 245 W).
    """
    run = tmp_path / name
    run.mkdir()
    if params is None:
        params = {'run': {'part': 'synthetic', 'layers': 4, 'control_start': 2},
                  'common': {'nominal_power': 250.0},
                  'scanner_bridge': {'hatch_angle': 90.0, 'layer_rotation': 0.0},
                  'silc': {'gamma': 0.2, 'reference': 40.0}}
    (run / 'params.yaml').write_text(yaml.safe_dump(params))
    write_layer(run, 0, layer_map(40, 50, 70))
    write_layer(run, 1, layer_map(40, 50, 70))
    write_layer(run, 2, layer_map(40, 43, 50))
    write_layer(run, 3, layer_map(41, 41, 41))
    p2 = np.full(SHAPE, np.nan)
    p2[edge_mask_by_hand()] = 230.0
    run_files.save_power_npz(run_files.power_npz_path(run / 'layers', 2), p2, 2, GRID,
                             250.0, 100.0, 300.0, 40.0)
    p3 = np.full(SHAPE, 245.0)
    p3[edge_mask_by_hand()] = 220.0
    p3[tail_mask()] = 210.0
    run_files.save_power_npz(run_files.power_npz_path(run / 'layers', 3), p3, 3, GRID,
                             250.0, 100.0, 300.0, 40.0)
    return run


def test_regions_match_hand_masks():
    masks = regions.region_masks(part_mask(), 90.0)
    np.testing.assert_array_equal(masks['edge'], edge_mask_by_hand())
    np.testing.assert_array_equal(masks['interior'], interior_by_hand())
    np.testing.assert_array_equal(masks['short'], tail_mask())
    assert masks['all'].sum() == 84
    assert 'corner' not in masks
    masks = regions.region_masks(part_mask(), 90.0, corner=2.0)
    np.testing.assert_array_equal(masks['corner'], tail_mask())


def test_corner_is_the_band_at_the_far_side_by_hand():
    part = part_mask()
    assert regions.corner_width(0.1, 0.5) == pytest.approx(2.0)
    assert regions.corner_width(0.05, 0.5) == 1.0
    # 3 voxels from x = 13: centres at x >= 10 add column ix 10 (rows 1..8)
    wide = regions.corner_mask(part, 90.0, 3.0)
    expected = tail_mask()
    expected[1:9, 10] = True
    np.testing.assert_array_equal(wide, expected)
    # hatch along x: tracks follow along -y, so the far side is the bottom face y = 1
    # (offset -1); centres with offset >= -3 are rows iy 1 and 2
    bottom = regions.corner_mask(part, 0.0, 2.0)
    expected = np.zeros(SHAPE, dtype=bool)
    expected[1:3, 1:11] = True
    np.testing.assert_array_equal(bottom, expected)
    # a far side given (from the part's geometry) moves the band: x = 12 adds column ix 10
    given = regions.corner_mask(part, 90.0, 2.0, far=12.0)
    assert set(np.nonzero(given.any(axis=0))[0]) == {10, 11, 12}
    assert not regions.corner_mask(np.zeros(SHAPE, dtype=bool), 90.0, 2.0).any()
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match='corner width'):
            regions.corner_mask(part, 90.0, bad)


def _last_track_voxels(plan, tracks=10):
    """Part mask and the voxels most of whose samples lie on the plan's last hatch tracks."""
    from pbf_core import scanpath
    g = plan.grid
    hatch = np.flatnonzero(plan.vectors.kinds == scanpath.KIND_HATCH)
    last = np.zeros(len(plan.vectors.starts), dtype=bool)
    last[hatch[-tracks:]] = True
    on_last = last[plan.samples.vector]
    total = np.bincount(plan.voxel, minlength=g.num_voxels)
    from_last = np.bincount(plan.voxel, weights=on_last, minlength=g.num_voxels)
    return ((total > 0).reshape(g.ny, g.nx), (from_last > 0.5 * total).reshape(g.ny, g.nx),
            (from_last > 0).reshape(g.ny, g.nx))


def test_corner_is_the_plans_last_ten_tracks():
    # Independent of the mask's geometry: the scan planner's own samples, each on a known
    # hatch vector. On the prism (demo grid: 0.5 mm voxels from x = -1) the corner is
    # exactly the voxels of the last ten tracks (x from 9.05 to 9.95 mm).
    from pbf_core import geometry, scanpath
    params = scanpath.ScanParams(voxel_size=0.5)
    width = regions.corner_width(RunConfig().hatch_spacing, 0.5)
    prism = geometry.prism()
    plan = scanpath.plan_layer(prism, 0, params)
    part, truth, _ = _last_track_voxels(plan)
    far = regions.far_side(prism.section(0), 90.0, plan.grid)
    assert far == pytest.approx((10.0 + 1.0) / 0.5)
    corner = regions.corner_mask(part, 90.0, width, far)
    np.testing.assert_array_equal(corner, truth)
    assert corner.sum() == 4
    # The half ellipsoid's rotated layers: the band agrees with the majority rule but for
    # a few voxels across the band's edge (2 of them hold no sample of the last ten tracks,
    # though one of the last twelve: the band's edge cuts voxels at a slant).
    ell = geometry.half_ellipsoid()
    wrong = total = 0
    for layer in range(0, 100, 7):
        plan = scanpath.plan_layer(ell, layer, params)
        part, truth, _ = _last_track_voxels(plan)
        _, _, touched = _last_track_voxels(plan, tracks=12)
        far = regions.far_side(ell.section(layer), plan.hatch_angle, plan.grid)
        corner = regions.corner_mask(part, plan.hatch_angle, width, far)
        assert not (corner & ~touched).any(), layer
        wrong += int((corner != truth).sum())
        total += int(truth.sum())
    assert total > 250 and wrong <= 0.06 * total, (wrong, total)


def test_track_lengths_axis_aligned_and_prism_last_third():
    lengths = regions.track_lengths(part_mask(), 90.0)
    assert lengths[2, 3] == 8 and lengths[4, 11] == 2 and math.isnan(lengths[0, 0])
    lengths = regions.track_lengths(part_mask(), 0.0)
    assert lengths[4, 5] == 12 and lengths[1, 5] == 10
    # Prism-like triangle: column ix has height 9 - ix; chords <= 9 / 3 are the last
    # three columns, i.e. the last third of the x-extent (towards the apex).
    tri = np.zeros((9, 9), dtype=bool)
    for ix in range(9):
        tri[:9 - ix, ix] = True
    short = regions.short_track_mask(tri, 90.0)
    assert set(np.nonzero(short.any(axis=0))[0]) == {6, 7, 8}
    assert short[:, 6:].sum() == tri[:, 6:].sum()
    # Diagonal tracks through a 5 x 5 square: the centre's chord is about 5 sqrt(2) voxel
    # lengths (7 unit steps), the corners off the diagonal have 1.
    sq = np.ones((5, 5), dtype=bool)
    d = regions.track_lengths(sq, 45.0)
    assert d[2, 2] == 7 and d[0, 4] == 1 and d[4, 0] == 1


def test_layer_metrics_hand_computed():
    y = layer_map(40, 50, 70)
    counts = np.where(part_mask(), 3, 0)
    power = np.full(SHAPE, 250.0)
    power[edge_mask_by_hand()] = 230.0
    m = run_summary.layer_metrics(y.ravel(), counts.ravel(), SHAPE, 90.0, 40.0, power.ravel(),
                                  corner=2.0)
    assert (m['n_part'], m['n_edge'], m['n_interior'], m['n_short']) == (84, 34, 10, 4)
    assert m['n_corner'] == 4 and m['y_corner'] == pytest.approx(70.0)
    assert m['u_corner'] == pytest.approx(230.0)   # the tail voxels are edge voxels
    assert m['n_measured'] == 84
    # 30 edge voxels at 50, 4 tail voxels at 70, 50 others at 40
    assert m['y_mean'] == pytest.approx(3780 / 84)
    assert m['y_edge'] == pytest.approx(1780 / 34)
    assert m['y_interior'] == pytest.approx(40.0)
    assert m['y_short'] == pytest.approx(70.0)
    assert m['rms_error'] == pytest.approx(math.sqrt(6600 / 84))
    assert m['rms_error_edge'] == pytest.approx(math.sqrt(6600 / 34))
    assert m['rms_error_interior'] == pytest.approx(0.0)
    assert m['rms_error_short'] == pytest.approx(30.0)
    assert m['u_mean'] == pytest.approx((34 * 230 + 50 * 250) / 84)
    assert m['u_edge'] == pytest.approx(230.0)
    assert m['u_interior'] == pytest.approx(250.0)
    no_ref = run_summary.layer_metrics(y.ravel(), counts.ravel(), SHAPE, 90.0, None)
    assert math.isnan(no_ref['rms_error']) and 'u_mean' not in no_ref
    assert 'n_corner' not in no_ref            # no corner width given
    with pytest.raises(ValueError, match='grid needs'):
        run_summary.layer_metrics(y.ravel()[:-1], counts.ravel(), SHAPE, 90.0, 40.0)


def test_power_npz_roundtrip(tmp_path):
    p = np.full(GRID.num_voxels, np.nan)
    p[3] = 200.0
    path = run_files.save_power_npz(tmp_path / 'layers' / 'power_7.npz', p, 7, GRID,
                                    250.0, 100.0, 300.0, None)
    assert path.exists() and sorted(x.name for x in path.parent.iterdir()) == ['power_7.npz']
    pf = run_files.load_power_npz(path)
    assert pf.layer == 7 and pf.grid.same_as(GRID) and math.isnan(pf.reference)
    assert (pf.nominal_power, pf.min_power, pf.max_power) == (250.0, 100.0, 300.0)
    np.testing.assert_array_equal(np.isnan(pf.power), np.isnan(p))
    assert pf.filled()[3] == 200.0 and pf.filled()[0] == 250.0
    assert run_files.list_power_npz(tmp_path / 'layers') == [(7, path)]
    run_files.save_power_npz(tmp_path / 'g.npz', [1.0, 2.0], 0, None, 1, 0, 2)
    assert run_files.load_power_npz(tmp_path / 'g.npz').grid is None
    with pytest.raises(ValueError, match='voxels'):
        run_files.save_power_npz(tmp_path / 'bad.npz', [1.0], 0, GRID, 1, 0, 2)


def test_summarize_run(tmp_path):
    run = make_run(tmp_path)
    s = run_summary.summarize_run(run)
    assert s['reference'] == 40.0 and s['reference_source'] == 'power tables'
    assert s['control_start'] == 2 and s['nominal_power'] == 250.0
    assert [e['layer'] for e in s['layers']] == [0, 1, 2, 3]
    e0, e1, e2, e3 = s['layers']
    assert e0['y_mean'] == pytest.approx(45.0) and e0['y_short'] == pytest.approx(70.0)
    assert e0['u_mean'] == 250.0 and not e0['has_power_table'] and not e0['controlled']
    assert e0['samples_received'] == 100 and e0['samples_expected'] == 100
    assert e2['u_edge'] == 230.0 and e2['u_interior'] == 250.0 and e2['controlled']
    assert e3['u_short'] == 210.0 and e3['u_interior'] == 245.0
    assert e3['u_edge'] == pytest.approx((30 * 220 + 4 * 210) / 34)
    assert e2['y_edge'] == pytest.approx((30 * 43 + 4 * 50) / 34)
    assert e2['within_10pct_edge'] and not e2['within_10pct_short']
    assert e0['within_10pct_interior'] and not e0['within_10pct_edge']
    t = s['totals']
    assert t['settling_layer_interior'] == 2 and t['settling_layer_edge'] == 2
    assert t['settling_layer_short'] == 3 and t['settling_layer_regions'] == 3
    assert t['settling_layer_corner'] == 3
    # no part geometry for 'synthetic': the corner's far side comes from the map
    assert e0['corner_far_side'] is None and 'voxel map' in s['regions']['corner']
    assert e3['u_corner'] == 210.0 and s['regions']['corner_width_voxels'] == 2.0
    assert t['window_start'] == 3 and t['window_end'] == 3
    assert t['rms_error'] == pytest.approx(1.0) and t['rms_error_edge'] == pytest.approx(1.0)
    assert t['mean_abs_edge_error'] == pytest.approx(1.0)
    assert t['final_u_edge'] < t['final_u_interior']
    # a wider window, and an explicit reference
    s2 = run_summary.summarize_run(run, reference=41.0, window_start=2)
    assert s2['reference_source'] == 'given' and s2['layers'][3]['rms_error'] == 0.0
    assert s2['totals']['mean_abs_edge_error'] == pytest.approx(
        (abs((30 * 43 + 4 * 50) / 34 - 41)) / 2)


def test_reference_fallbacks(tmp_path):
    params = {'run': {'part': 'synthetic', 'control_start': 2},
              'scanner_bridge': {'hatch_angle': 90.0}, 'silc': {'reference': 'auto'}}
    run = make_run(tmp_path, params=params)
    for p in (run / 'layers').glob('power_*.npz'):
        p.unlink()
    s = run_summary.summarize_run(run)
    # auto: median of the interior of layer 1 (control_start - 1) = 40
    assert s['reference'] == 40.0 and s['reference_source'].startswith('auto')
    assert s['layers'][3]['u_mean'] == 250.0
    # open loop: the auto reference still comes from layer control_start - 1 (here 0, whose
    # interior is 40; the last layer's is 41)
    (run / 'params.yaml').write_text(yaml.safe_dump({'run': {'open_loop': True,
                                                             'control_start': 1}}))
    s = run_summary.summarize_run(run)
    assert s['reference'] == 40.0 and s['reference_source'].endswith('layer 0')
    assert s['control_start'] is None
    (run / 'params.yaml').write_text(yaml.safe_dump({'run': {'open_loop': True}}))
    assert run_summary.summarize_run(run)['reference'] == 41.0
    (run / 'params.yaml').write_text(yaml.safe_dump({'run': {'open_loop': True,
                                                             'control_start': 2},
                                                     'common': {'nominal_power': 240.0},
                                                     'silc': {'reference': 42.5}}))
    s = run_summary.summarize_run(run)
    assert s['reference'] == 42.5 and s['control_start'] is None
    # no power files: the layers ran at the configuration's nominal power
    assert s['nominal_power'] == 240.0 and s['layers'][0]['u_mean'] == 240.0
    assert s['totals']['window_start'] == 0


def test_write_summary_is_strict_json(tmp_path):
    run = make_run(tmp_path)
    # layer 4 is the bare rectangle: no tail, so no short-track voxels (mean = null)
    y = np.full(SHAPE, np.nan)
    y[1:9, 1:11] = 40.0
    write_layer(run, 4, y)
    path = run_summary.write_summary(run)
    assert path == run / 'summary.json'
    text = path.read_text()
    assert 'NaN' not in text and 'Infinity' not in text
    data = json.loads(text)
    assert data['layers'][4]['n_short'] == 0 and data['layers'][4]['y_short'] is None
    assert data == run_summary.read_summary(run)
    assert not [p for p in run.iterdir() if p.name.endswith('.tmp')]


def test_check_summary_against_maps(tmp_path):
    run = make_run(tmp_path)
    summary = json.loads(run_summary.write_summary(run).read_text())
    maps = []
    for layer in range(4):
        r = load_layer_npz(run / 'layers' / f'layer_{layer}.npz')
        maps.append((layer, r.y_s.astype(np.float32), r.counts))
    assert run_summary.check_summary_against_maps(summary, maps) < 1e-4
    bad = list(maps)
    vals = bad[1][1].copy()
    vals[np.nonzero(np.isfinite(vals))[0][0]] += 8.4
    bad[1] = (1, vals, bad[1][2])
    # voxel (1, 1) is an edge voxel: the edge mean moves by 8.4 / 34
    assert run_summary.check_summary_against_maps(summary, bad) >= 8.4 / 34 - 1e-6
    assert run_summary.check_summary_against_maps(summary, maps[:3]) == math.inf
    # the corner is recomputed with the summary's far side: x = 12 voxels widens it from
    # the 4 tail voxels (70) by column ix 10 (6 edge voxels at 50, 2 at 40), so its mean
    # is 55 instead of the summary's 70
    summary['layers'][0]['corner_far_side'] = 12.0
    assert run_summary.check_summary_against_maps(summary, maps) == pytest.approx(15.0)
    # a summary without the corner (version 1) is checked on the other regions
    del summary['regions']['corner_width_voxels']
    for entry in summary['layers']:
        for key in [k for k in entry if 'corner' in k]:
            del entry[key]
    assert run_summary.check_summary_against_maps(summary, maps) < 1e-4
    assert run_summary.check_summary_against_maps(summary, maps + [(9, vals, maps[0][2])]) \
        == math.inf


def test_bad_run_dirs(tmp_path):
    with pytest.raises(FileNotFoundError, match='does not exist'):
        run_summary.summarize_run(tmp_path / 'nope')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(ValueError, match='no layer maps'):
        run_summary.summarize_run(tmp_path / 'empty')
    run = make_run(tmp_path)
    (run / 'params.yaml').unlink()
    with pytest.raises(ValueError, match='cannot read .*params.yaml'):
        run_summary.summarize_run(run)


def _gain_summary():
    """Layers 0-19, control from 10: edge power falls 2 W per layer, y = 10 + 0.5 u + noise."""
    wiggle = [0.1, -0.1, 0.05, -0.05]           # deterministic, zero mean per 4 layers
    rows = []
    for layer in range(20):
        u_edge = 250.0 - 2.0 * max(layer - 9, 0)
        rows.append({'layer': layer, 'u_edge': u_edge,
                     'y_edge': 10.0 + 0.5 * u_edge + wiggle[layer % 4],
                     'u_interior': 250.0, 'y_interior': 40.0 + wiggle[layer % 4],
                     'u_short': None if layer == 12 else 250.0 - 3.0 * max(layer - 9, 0),
                     'y_short': 5.0 + 0.2 * (250.0 - 3.0 * max(layer - 9, 0)),
                     'u_mean': 250.0, 'y_mean': float('nan'),
                     'n_edge': 30, 'n_interior': 50, 'n_short': 12, 'n_part': 80})
    return {'control_start': 10, 'layers': rows}


def test_region_gains_recover_the_slope():
    gains = run_summary.region_gains(_gain_summary())
    edge = gains['edge']
    assert edge['layers'] == 11 and edge['power_range'] == 20.0      # layers 9-19
    assert edge['first_layer'] == 9 and edge['powers'][0] == 250.0 and len(edge['sizes']) == 11
    assert edge['gain'] == pytest.approx(0.5, abs=0.01)
    assert 0 < edge['gain_stderr'] < 0.01
    assert edge['intercept'] == pytest.approx(10.0, abs=2.5)
    short = gains['short']                 # exact line; layer 12 has no power and is skipped
    assert short['layers'] == 10 and short['gain'] == pytest.approx(0.2, rel=1e-9)
    assert short['gain_stderr'] == pytest.approx(0.0, abs=1e-9)
    assert edge['reason'] is None
    for region in ('interior', 'all'):     # power never moved / no finite sizes
        assert gains[region]['gain'] is None and gains[region]['gain_stderr'] is None
    assert gains['interior']['reason'] == 'power spans 0 W'
    assert gains['all']['layers'] == 0
    assert gains['all']['reason'] == '0 layers with a size and a power'
    # a region that changes (the half ellipsoid's sections): no line through its points
    changing = _gain_summary()
    changing['layers'][15]['n_edge'] = 31
    assert run_summary.region_gains(changing)['edge']['reason'] == (
        'the region changes from layer to layer')
    # from layer 15 on: 5 points, still the same slope
    late = run_summary.region_gains(_gain_summary(), first_layer=15)['edge']
    assert late['layers'] == 5 and late['gain'] == pytest.approx(0.5, abs=0.03)
    # a smaller spread than min_power_range gives no gain
    assert run_summary.region_gains(_gain_summary(), min_power_range=25.0)['edge']['gain'] is None
