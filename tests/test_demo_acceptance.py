# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""The paper's two experiments on the simulated plant, at full length, and their acceptance lines.

Each experiment runs the default demo twice, closed loop and open loop, with every node a
process (``pbf demo``), and compares the runs' ``summary.json``:

* prism, control from layer 10, gamma 0.2: by layer 20 every region's mean melt-pool area
  is within 10 % of the reference; the edge RMS error is at least 50 % below the open-loop
  run's; edge powers end below interior powers;
* half ellipsoid, 67 degree rotation, control from layer 10: the edge-average error over
  layers 20 to the end is at least 50 % below the open-loop run's.

The prism's closed loop runs twice: on one host, and split over two hosts through faults
(``conftest.split_prism``: network namespaces joined by a veth link, 5 % packet loss, each
node killed once; root only, skipped elsewhere with the reason), which passes every prism
check and whose tables must equal the one host's to 1e-4 W.
"""

from pathlib import Path
import subprocess
import sys

import numpy as np
from pbf_core import run_files, run_summary
import pytest

pytestmark = pytest.mark.slow


def demo(out: Path, *args: str) -> dict:
    """Run ``pbf demo ARGS --out OUT`` and return its summary."""
    res = subprocess.run([sys.executable, '-m', 'pbf_tools.cli', 'demo', *args, '--out',
                          str(out)], capture_output=True, text=True, timeout=1800)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return run_summary.read_summary(out / 'summary.json')


def by_layer(summary: dict) -> dict:
    return {row['layer']: row for row in summary['layers']}


def edge_rms(summary: dict, reference: float, first: int) -> float:
    """RMS over layers >= first of the edge-mean error (NaN layers skipped)."""
    errs = [row['y_edge'] - reference for row in summary['layers']
            if row['layer'] >= first and row.get('y_edge') is not None]
    return float(np.sqrt(np.mean(np.square(errs))))


@pytest.fixture(scope='module')
def prism_runs(tmp_path_factory):
    """Return the cache of the prism's one-host runs, each made when first asked for."""
    return {'tmp': tmp_path_factory.mktemp('prism')}


def prism_run(runs: dict, kind: str) -> dict:
    """Return the summary of the one-host prism run ``kind``: closed or open."""
    if kind not in runs:
        runs[kind] = demo(runs['tmp'] / kind, *{'closed': (), 'open': ('--open-loop',)}[kind])
    return runs[kind]


@pytest.fixture(scope='module', params=['one host', 'split hosts'])
def prism(request, prism_runs):
    """Return the closed-loop and open-loop summaries; closed on one host or split hosts.

    The split run is ``conftest.split_prism`` (through 5 % packet loss and a kill of each
    node; root only, skipped elsewhere with the reason).
    """
    if request.param == 'one host':
        closed = prism_run(prism_runs, 'closed')
    else:
        closed = run_summary.read_summary(request.getfixturevalue('split_prism')
                                          / 'summary.json')
    return closed, prism_run(prism_runs, 'open')


def power_tables(run_dir: Path) -> dict:
    """Return SILC's tables of a run, by layer."""
    return {k: run_files.load_power_npz(p).power
            for k, p in run_files.list_power_npz(Path(run_dir) / 'layers')}


def test_split_hosts_give_the_one_host_tables(prism_runs, split_prism):
    one = power_tables(prism_run(prism_runs, 'closed')['run_dir'])
    split = power_tables(split_prism)
    assert sorted(one) == sorted(split) == list(range(1, 31))
    assert max(float(np.nanmax(np.abs(one[k] - split[k]))) for k in one) <= 1e-4


@pytest.fixture(scope='module')
def ellipsoid(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('ellipsoid')
    closed = demo(tmp / 'closed', '--part', 'half_ellipsoid')
    open_ = demo(tmp / 'open', '--part', 'half_ellipsoid', '--open-loop')
    return closed, open_


@pytest.mark.parametrize('region', ['interior', 'edge', 'short', 'corner'])
def test_prism_region_within_10_percent_by_layer_20(prism, region):
    # The paper's regions (its edges, its corner: the rightmost ten tracks, and the rest)
    # and the short-track third of the part, on the default plant (calibrated to the
    # paper's machine, pbf_core.plant.PAPER_MACHINE_CURVE).
    closed, open_ = prism
    ref = closed['reference']
    value = by_layer(closed)[20][f'y_{region}']
    assert abs(value - ref) <= 0.1 * ref, (region, value, ref)
    if region != 'interior':    # and they were "well above" the reference before control
        assert by_layer(closed)[9][f'y_{region}'] > 1.2 * ref
        assert by_layer(open_)[20][f'y_{region}'] > 1.2 * ref


def test_prism_edge_and_short_track_regions_stay_within_10_percent(prism):
    # Not a settling through noise: from layer 20 to the end. (The corner's 4 voxels of 1-7
    # frames each are noisier, +-5 %; it is checked at layer 20 as the paper states it.)
    closed, _ = prism
    ref = closed['reference']
    rows = by_layer(closed)
    for region in ('edge', 'short', 'interior'):
        assert all(abs(rows[k][f'y_{region}'] - ref) <= 0.1 * ref for k in range(20, 30)), \
            region


def test_prism_edge_rms_error_halved_against_open_loop(prism):
    closed, open_ = prism
    ref = closed['reference']
    first = closed['control_start'] + 10
    assert edge_rms(closed, ref, first) <= 0.5 * edge_rms(open_, ref, first)


def test_prism_edge_power_ends_below_interior(prism):
    closed, open_ = prism
    last = closed['layers'][-1]
    assert last['u_edge'] < last['u_interior']
    # The open loop never left the nominal power.
    assert all(abs(row['u_edge'] - 250.0) < 1e-6 for row in open_['layers'])


def test_ellipsoid_edge_error_halved_from_layer_20(ellipsoid):
    closed, open_ = ellipsoid
    ref = closed['reference']

    def mean_abs_edge(summary):
        errs = [abs(row['y_edge'] - ref) for row in summary['layers']
                if row['layer'] >= 20 and row.get('y_edge') is not None]
        return float(np.mean(errs))

    assert len(closed['layers']) == len(open_['layers']) >= 90
    assert mean_abs_edge(closed) <= 0.5 * mean_abs_edge(open_)
    # the paper's camera set-up for this part: "the reference output is 75" (px at 250 W)
    assert 72.0 <= ref <= 78.0, ref
    assert open_['reference'] == pytest.approx(ref, rel=0.02)


def test_offline_loop_reproduces_the_prism_demo(prism, offline_of):
    # pbf tune's in-process loop with the closed-loop demo's params.yaml: the same region
    # means and powers in all 30 layers, so gains tuned with it are the demo's (and the
    # fault tests may take it for the uninterrupted one-host run).
    # Split over two hosts, the controller's maps are the VoxelMap messages' float32 values
    # (the voxelizer's own files keep float64): region means within 1e-5 px there.
    closed, _ = prism
    offline = run_summary.read_summary(offline_of(closed['run_dir']) / 'summary.json')
    tolerance = 1e-5 if (Path(closed['run_dir']) / 'hosts').is_dir() else 1e-6
    assert offline['reference'] == pytest.approx(closed['reference'], abs=tolerance)
    assert len(offline['layers']) == len(closed['layers']) == 30
    for a, b in zip(closed['layers'], offline['layers']):
        for key in ('y_edge', 'y_short', 'y_corner', 'y_interior', 'u_edge', 'u_interior',
                    'u_short', 'u_corner'):
            assert b[key] == pytest.approx(a[key], abs=tolerance), (a['layer'], key)


def no_frame_lost(summaries) -> None:
    # Every layer's map averages every frame its job yields (the maps above would otherwise
    # compare layers with holes).
    for summary in summaries:
        incomplete = [(row['layer'], row['samples_received'], row['samples_expected'])
                      for row in summary['layers']
                      if row['samples_received'] != row['samples_expected']]
        assert incomplete == [], incomplete
        assert all(row['samples_expected'] > 0 for row in summary['layers'])


def test_no_frame_is_lost_in_the_prism_runs(prism):
    no_frame_lost(prism)


def test_no_frame_is_lost_in_the_ellipsoid_runs(ellipsoid):
    no_frame_lost(ellipsoid)


def tune_prism(params: Path, out: Path):
    """Run ``pbf tune --gamma 0.2 --params PARAMS --json`` on the prism.

    Returns the JSON result and its closed-loop and open-loop rows.
    """
    import json
    res = subprocess.run([sys.executable, '-m', 'pbf_tools.cli', 'tune', '--gamma', '0.2',
                          '--params', str(params), '--out', str(out), '--json'],
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    result = json.loads(res.stdout)
    assert result['at_layer'] == 20 and result['control_start'] == 10
    rows = {row['run']: row for row in result['runs']}
    return result, rows['gamma 0.2'], rows['open loop']


def test_the_plants_default_curve_is_the_fit_of_the_papers_gain(tmp_path):
    # The default plant's calibration (pbf_core.plant.PAPER_MACHINE_CURVE) is what
    # `pbf plant-curve --measured` fits to an interior curve A ~ P^3 (the elasticity the
    # paper's convergence needs, docs/design-notes.md "Plant calibration"), not hand-edited
    # numbers; and the plant node, pbf demo and pbf plant-curve all start from it.
    from pbf_core import plant
    import yaml
    measured = tmp_path / 'area_power.csv'
    measured.write_text('power_W,area_px\n' + ''.join(
        f'{p},{40.0 * (p / 250.0) ** 3:.2f}\n' for p in (150, 200, 250, 300, 350)))
    fit = tmp_path / 'fit.yaml'
    res = subprocess.run([sys.executable, '-m', 'pbf_tools.cli', 'plant-curve', '--measured',
                          str(measured), '--out', str(fit)], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    text = yaml.safe_load(fit.read_text())['sim_plant']['absorptivity_curve']
    # the compiled engine reproduces the step-by-step loop the curve was fitted on within its
    # bounds (docs/design-notes.md, "Plant"), which moves the fit by up to 0.05 %
    fitted = plant.parse_absorptivity_curve(text)
    assert [p for p, _ in fitted] == [p for p, _ in plant.PAPER_MACHINE_CURVE]
    np.testing.assert_allclose([e for _, e in fitted],
                               [e for _, e in plant.PAPER_MACHINE_CURVE], rtol=1e-3)
    # the plant's interior curve with it: elasticity about 3 (the conduction plant's 1.5)
    res = subprocess.run([sys.executable, '-m', 'pbf_tools.cli', 'plant-curve', '--powers',
                          '225,250,275', '--json'], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    import json
    mid = json.loads(res.stdout)['plant'][1]
    assert 2.6 <= mid['elasticity'] <= 3.4, mid


def test_the_bare_conduction_plant_is_too_slow_for_the_papers_corner(tmp_path):
    # Why the plant is calibrated: the conduction physics alone (config/conduction_only.yaml,
    # a constant absorptivity) gives an area elasticity of ~1.5, and with it gamma 0.2 leaves
    # the short-track region and the paper's corner outside 10 % at layer 20 (+12 % and +23 %
    # on seed 0, docs/design-notes.md), while edge and interior pass as on the default plant.
    conduction = Path(__file__).resolve().parents[1] / 'config' / 'conduction_only.yaml'
    result, closed, open_ = tune_prism(conduction, tmp_path / 'tune')
    errors = closed['error_pct_at_layer']
    assert abs(errors['interior']) <= 10.0 and abs(errors['edge']) <= 10.0, errors
    assert 10.0 < errors['short'] < 16.0, errors
    assert 16.0 < errors['corner'] < 30.0, errors
    import yaml
    run_dir = Path(result['run_dirs']['gamma 0.2'])
    assert yaml.safe_load((run_dir / 'params.yaml').read_text())['sim_plant'] == {
        'absorptivity_curve': ''}


@pytest.mark.parametrize('seed', [1, 2])
def test_prism_acceptance_margins_hold_on_other_noise_seeds(seed, tmp_path):
    # The demo's runs above use the plant's default noise seed (0). The same loop in one
    # process (`pbf tune`, the demo's, see test_offline_loop_reproduces_the_prism_demo) on
    # other seeds: the acceptance does not rest on one draw of the noise. Measured on seeds
    # 0-5 (docs/design-notes.md): corner +7.0 to +8.7 % at layer 20, short-track +3.5 to
    # +6.3 %, edge RMS 0.053-0.069 of the open loop's, final edge power 239-241 W.
    params = tmp_path / 'seed.yaml'
    params.write_text(f'sim_plant: {{seed: {seed}}}\n')
    result, closed, open_ = tune_prism(params, tmp_path / 'tune')
    for region in ('interior', 'edge', 'short', 'corner'):
        assert abs(closed['error_pct_at_layer'][region]) <= 10.0, (region, closed)
    # a different draw of the noise still shows the open loop's hot edge
    assert open_['error_pct_at_layer']['edge'] > 20.0
    assert closed['edge_rms_vs_open_loop'] <= 0.5
    assert closed['final_u_edge'] < closed['final_u_interior']
    import yaml
    run_dir = Path(result['run_dirs']['gamma 0.2'])
    assert yaml.safe_load((run_dir / 'params.yaml').read_text())['sim_plant']['seed'] == seed
    summary = run_summary.read_summary(run_dir / 'summary.json')
    assert [row['layer'] for row in summary['layers']] == list(range(30))
