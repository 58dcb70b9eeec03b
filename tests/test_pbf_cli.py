# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""``pbf plan``, ``pbf job inspect``, ``pbf analyze`` and ``pbf plant-curve``."""

import io
import json
import math
from pathlib import Path
import subprocess
import sys

from pbf_core import jobfile
from pbf_core.grid import VoxelGrid
import pytest

FIXTURE = (Path(__file__).resolve().parents[2] / 'shared' / 'fixtures' / 'scan_xml'
           / 'third_party_scan_1.xml')
if not FIXTURE.exists():  # the repository may be checked out elsewhere
    FIXTURE = Path('/work/shared/fixtures/scan_xml/third_party_scan_1.xml')


def pbf(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'pbf_tools.cli', *args], capture_output=True,
                          text=True, timeout=timeout)


def one_line_error(res: subprocess.CompletedProcess) -> None:
    assert res.returncode != 0
    assert 'Traceback' not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_plan_writes_jobs_and_plan_json(tmp_path):
    out = tmp_path / 'plan'
    res = pbf('plan', '--part', 'half_ellipsoid', '--layers', '0:3', '--out', str(out))
    assert res.returncode == 0, res.stderr
    info = json.loads((out / 'plan.json').read_text())
    grid = VoxelGrid.from_dict(info['grid'])
    assert grid.voxel_size == 0.5 and grid.num_voxels > 0
    assert [row['layer'] for row in info['layers']] == [0, 1, 2]
    for row in info['layers']:
        xml = out / f'scan_{row["layer"]}.xml'
        assert (out / f'scan_{row["layer"]}.rtc5').is_file()
        job = jobfile.read_job(xml, strict=True)
        assert job.layer_num == row['layer']
        assert jobfile.job_samples(job, 2000.0).num_samples == row['num_samples']
    # 67 degrees of rotation per layer.
    angles = [row['hatch_angle'] for row in info['layers']]
    assert angles[1] == pytest.approx((angles[0] + 67.0) % 180.0)


def test_job_inspect_json_of_own_job(tmp_path):
    pbf('plan', '--part', 'prism', '--layers', '0:1', '--out', str(tmp_path))
    res = pbf('job', 'inspect', str(tmp_path / 'scan_0.xml'), '--strict', '--json')
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    for key in ('layer', 'num_paths', 'num_segments', 'num_marks', 'num_jumps',
                'mark_length_mm', 'num_samples', 'power_min', 'power_max', 'problems'):
        assert key in info
    assert info['problems'] == [] and info['power_min'] == info['power_max'] == 250.0
    assert info['num_samples'] == int(info['mark_length_mm'] / 0.4)


def test_plan_delays_and_inspect_turnarounds(tmp_path):
    res = pbf('plan', '--part', 'prism', '--layers', '0:1', '--jump-delay', '0',
              '--mark-delay', '0', '--out', str(tmp_path))
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / 'plan.json').read_text())['delays_us']['jump_delay'] == 0.0
    xml = str(tmp_path / 'scan_0.xml')
    info = json.loads(pbf('job', 'inspect', xml, '--json').stdout)
    assert info['velocity_profiles']['mark']['jump_delay'] == 0.0
    assert info['velocity_profiles']['mark']['laser_on_delay'] == 100.0
    turn = info['turnarounds']
    # laser on/off delays cancel; the 0.112 mm jumps at 2000 mm/s remain
    assert turn['count'] == turn['below_plant_resolution'] == 99
    assert turn['shortest_laser_off_us'] == pytest.approx(55.9, abs=0.1)
    text = pbf('job', 'inspect', xml).stdout
    assert 'turnarounds (jumps <= 0.5 mm): 99, shortest laser-off 56 us; 99 below the 300 us' \
        in text
    assert 'velocity profile jump: 2000 mm/s, delays [us] laser_on 100' in text
    one_line_error(pbf('plan', '--part', 'prism', '--layers', '0:1', '--mark-delay', '-1',
                       '--out', str(tmp_path / 'bad')))


def test_job_inspect_third_party_fixture():
    strict = pbf('job', 'inspect', str(FIXTURE), '--strict')
    one_line_error(strict)
    assert 'line' in strict.stderr and 'Path' in strict.stderr
    lenient = pbf('job', 'inspect', str(FIXTURE), '--json')
    assert lenient.returncode == 0, lenient.stderr
    info = json.loads(lenient.stdout)
    assert info['num_paths'] == 5
    assert any('SegStyle' in p for p in info['problems'])


def pbf_here(capsys, *args: str):
    """Run ``pbf`` in this process (no interpreter start-up): ``(exit code, stdout, stderr)``."""
    from pbf_tools import cli
    capsys.readouterr()
    rc = cli.main(list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


def one_line_error_here(capsys, *args: str) -> None:
    rc, _, err = pbf_here(capsys, *args)
    assert rc != 0 and len(err.strip().splitlines()) == 1, err


def test_analyze_prism_layer_on_the_control_model():
    # the demo's grid (0.5 mm voxels): 220 voxels visited, all measured, G_s of full rank;
    # D_L within the model's reach only, so the Eq. D_remark ratio is a number; the layer's
    # models build and check within the 10 s asked, in CPU time (~0.8 s unloaded), which a
    # loaded machine does not stretch
    res = pbf('analyze', '--part', 'prism', '--layer', '12', '--json', timeout=300)
    assert res.returncode == 0, res.stderr
    assert 'pbf analyze: prism layer 12, control model, 2000 Hz' in res.stderr
    info = json.loads(res.stdout)
    assert info['model'] == 'control' and 0 < info['cpu_seconds'] < 10.0
    assert 0 < info['control_model_build_s'] <= info['seconds']
    assert info['num_samples'] == 1255 and info['empty_voxels'] == 0
    assert info['G_s_full_row_rank'] and info['rank_G_s'] == info['num_voxels'] == 220
    assert info['theorem1_holds']
    ratio = info['worst_adjacent_ratio']
    assert isinstance(ratio, float) and math.isfinite(ratio) and ratio > 0
    assert info['adjacent_pairs'] > 100_000
    assert info['adjacent_pairs'] + info['adjacent_pairs_skipped'] == 1255 * 1254 // 2
    assert 0 < info['adjacent_share_below_half'] < 1
    assert info['D_L_MB'] == pytest.approx(info['D_L_nnz'] * 12e-6, rel=0.01)
    # Theorem 3's other conditions (D_L >= 0, forward P, average Q) hold by construction
    assert info['theorem3_holds'] == info['D_L_diagonally_dominant']
    # the control model knows where the layer runs hot: its carried heat per watt spreads
    # over the voxels (edges, turnarounds and short tracks several times the interior's)
    carried = info['carried_K_per_W']
    assert carried['max'] > 3 * carried['median'] > 3 * carried['min'] > 0
    assert carried['relative_sd'] > 0.3


def test_analyze_prism_layer_at_20_khz(capsys):
    # ten times the samples (12,552): D_L stays sparse (13 M of its 158 M entries) and the
    # layer builds and checks well within the 2 minutes asked, in CPU time (~5-7 s)
    rc, out, err = pbf_here(capsys, 'analyze', '--part', 'prism', '--layer', '12',
                            '--sample-rate', '20000', '--json')
    assert rc == 0, err
    info = json.loads(out)
    assert info['num_samples'] == 12552 and info['rank_G_s'] == info['num_voxels'] == 220
    assert 0 < info['cpu_seconds'] < 120.0
    assert 0 < info['D_L_nnz'] < 0.1 * 12552 ** 2
    assert math.isfinite(info['worst_adjacent_ratio'])


def test_analyze_keeps_the_papers_fd_model(capsys):
    # a small layer (the half ellipsoid's 97th, 93 samples): the same samples, voxels and
    # rank with both models; the FD model's truncated D_L has zeros beside non-zero entries,
    # an infinite ratio (null), where the control model compares the pairs it reaches
    runs = {}
    for model in ('fd', 'control'):
        rc, out, err = pbf_here(capsys, 'analyze', '--part', 'half_ellipsoid', '--layer',
                                '97', '--model', model, '--json')
        assert rc == 0, err
        runs[model] = json.loads(out)
    fd, control = runs['fd'], runs['control']
    for key in ('num_samples', 'num_voxels', 'rank_G_s', 'empty_voxels'):
        assert fd[key] == control[key], key
    assert fd['num_samples'] == 93 and fd['G_s_full_row_rank']
    assert fd['model'] == 'fd' and fd['window_layers'] == 3 and 'D_L_error_bound' in fd
    assert fd['worst_adjacent_ratio'] is None
    for info in (fd, control):
        assert info['adjacent_pairs'] + info['adjacent_pairs_skipped'] == 93 * 92 // 2
    assert math.isfinite(control['worst_adjacent_ratio'])
    assert control['adjacent_pairs'] < fd['adjacent_pairs']


@pytest.fixture(scope='module')
def model_law_run(tmp_path_factory):
    """Run 6 prism layers of the model law from layer 4 (pbf tune's loop)."""
    from pbf_core.run_config import RunConfig
    from pbf_tools import tune
    out = tmp_path_factory.mktemp('analyze_run') / 'run'
    config = RunConfig.from_mapping({'run': {'layers': 6, 'control_start': 4},
                                     'silc': {'law': 'model'}}, part='prism', check=True)
    tune.run_offline(config, out, 'model law', out=io.StringIO())
    return out


def test_analyze_run_fits_the_controllers_model_to_its_maps(model_law_run, capsys):
    from pbf_core import run_files
    # an open-loop layer: the model's carried heat predicts where the map runs hot
    rc, out, err = pbf_here(capsys, 'analyze', '--run', str(model_law_run), '--layer', '3',
                            '--json')
    assert rc == 0, err
    info = json.loads(out)
    fit = info['fit']
    assert info['run'] == str(model_law_run.resolve()) and info['rank_G_s'] == 220
    assert fit['law'] == 'model' and fit['power'] == 'power_3.npz' and fit['voxels'] == 220
    assert fit['correlation'] >= 0.8
    assert fit['k_own_px_per_W'] is None and fit['k_carried_px_per_K'] > 0
    assert 0 < fit['rms_residual_px'] < fit['map_sd_px']
    # a controlled layer, as text: its powers vary, so the own scale is fitted too; beside
    # it the scales the run's law had learned from the same map (the next table's file)
    rc, out, err = pbf_here(capsys, 'analyze', '--run', str(model_law_run), '--layer', '5')
    assert rc == 0, err
    lines = dict(line.split(None, 1) for line in out.splitlines())
    assert lines['rank_G_s'] == '220' and lines['model'] == 'control'
    assert lines['fit.power'] == 'power_5.npz' and lines['fit.k_own_px_per_W'] != 'None'
    table = run_files.load_power_npz(model_law_run / 'layers' / 'power_6.npz')
    assert float(lines['fit.law_k_carried_px_per_K']) == pytest.approx(table.k_carried)
    # bad arguments: one line each
    for args in (('--layer', '7'), ('--layer', '3', '--model', 'fd')):
        one_line_error_here(capsys, 'analyze', '--run', str(model_law_run), *args)
    for run in (model_law_run / 'layers', model_law_run / 'missing'):
        one_line_error_here(capsys, 'analyze', '--run', str(run), '--layer', '3')
    for args in (('--radius', '0'), ('--horizon', '-1'), ('--floor', '1')):
        one_line_error_here(capsys, 'analyze', '--part', 'prism', *args)


def test_bad_arguments_and_files(tmp_path):
    one_line_error(pbf('plan', '--part', 'cube', '--layers', '0:1', '--out', str(tmp_path)))
    one_line_error(pbf('plan', '--part', 'prism', '--layers', '5:2', '--out', str(tmp_path)))
    one_line_error(pbf('job', 'inspect', str(tmp_path / 'missing.xml')))
    bad = tmp_path / 'bad.xml'
    bad.write_text('<Layer><Header>')
    one_line_error(pbf('job', 'inspect', str(bad)))
    one_line_error(pbf('analyze', '--part', 'prism', '--layer', '999'))


def test_plant_curve_prints_the_plants_gain():
    res = pbf('plant-curve', '--powers', '200,250,300', '--json', '--gamma', '0.2')
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    rows = info['plant']
    assert [r['power_W'] for r in rows] == [200.0, 250.0, 300.0]
    assert rows[0]['area_px'] < rows[1]['area_px'] < rows[2]['area_px']
    for r in rows:              # the columns are what they say
        assert r['contraction'] == pytest.approx(1.0 - 0.2 * r['gain_px_per_W'], abs=1e-12)
        assert r['gain_px_per_W'] == pytest.approx(
            r['elasticity'] * r['area_px'] / r['power_W'], rel=1e-9)
    assert 'plant 3/3: 300.0 W' in res.stderr          # progress
    # the default is the plant node's, calibrated to the paper's machine (A ~ P^3); an empty
    # curve gives the bare conduction plant, the same at 250 W and half as steep
    bare = pbf('plant-curve', '--powers', '200,250,300', '--json', '--absorptivity-curve', '')
    assert bare.returncode == 0, bare.stderr
    bare_rows = json.loads(bare.stdout)['plant']
    assert bare_rows[1]['area_px'] == pytest.approx(rows[1]['area_px'], rel=1e-6)
    assert 2.5 < rows[1]['elasticity'] < 3.5 and 1.3 < bare_rows[1]['elasticity'] < 1.9
    one_line_error(pbf('plant-curve', '--absorptivity', '0.5'))     # the curve would ignore it


def test_plant_curve_fit_writes_a_demo_params_file(tmp_path):
    from pbf_core import plant
    from pbf_tools import demo
    import yaml
    measured = tmp_path / 'machine.csv'
    # a steeper curve than conduction gives (A ~ P^3), in another camera's pixels
    measured.write_text('power_W,area_px\n' + ''.join(
        f'{p},{75.0 * (p / 250.0) ** 3:.3f}\n' for p in (200, 250, 300)))
    out, png = tmp_path / 'fit.yaml', tmp_path / 'fit.png'
    res = pbf('plant-curve', '--measured', str(measured), '--out', str(out), '--plot',
              str(png), '--sweep-points', '5')
    assert res.returncode == 0, res.stderr
    text = yaml.safe_load(out.read_text())['sim_plant']['absorptivity_curve']
    curve = dict(plant.parse_absorptivity_curve(text))
    assert list(curve) == [200.0, 250.0, 300.0] and curve[250.0] == 0.35
    assert curve[200.0] < 0.35 < curve[300.0]   # steeper than the plant: eta rises with P
    assert f"absorptivity_curve:='{text}'" in res.stdout
    assert png.stat().st_size > 10_000
    # the file is a valid pbf demo --params file, and the plant node takes the value
    args = type('Args', (), {'params': str(out), 'part': None, 'layers': None,
                             'control_start': None, 'open_loop': False})()
    params = demo.build_params(args)
    assert demo.node_parameters(params, 'sim_plant', tmp_path)['absorptivity_curve'] == text


def test_plant_curve_bad_arguments(tmp_path):
    one_line_error(pbf('plant-curve', '--powers', '250'))
    one_line_error(pbf('plant-curve', '--powers', '300,200'))
    one_line_error(pbf('plant-curve', '--part', 'cube'))
    one_line_error(pbf('plant-curve', '--absorptivity-curve', '150=0.3'))
    one_line_error(pbf('plant-curve', '--layer', '9999'))
    res = pbf('plant-curve', '--part', 'half_ellipsoid', '--layer', '98')
    one_line_error(res)
    assert 'no interior voxels' in res.stderr
    one_line_error(pbf('plant-curve', '--measured', str(tmp_path / 'missing.csv')))
    bad = tmp_path / 'bad.csv'
    bad.write_text('200,10\n250,forty\n')
    one_line_error(pbf('plant-curve', '--measured', str(bad)))
    curve = tmp_path / 'curve.csv'
    curve.write_text('200,30\n300,55\n')
    res = pbf('plant-curve', '--measured', str(curve), '--nominal-power', '350')  # outside
    one_line_error(res)
    assert 'nominal_power 350' in res.stderr


def test_tune_compares_gains_with_the_open_loop(tmp_path):
    fast = tmp_path / 'fast.yaml'
    fast.write_text('sim_plant: {mesh_size: 0.2, window_layers: 4}\n')
    out = tmp_path / 'tune'
    res = pbf('tune', '--layers', '4', '--control-start', '2', '--params', str(fast),
              '--gamma', '0.2,0.4', '--out', str(out), '--plot', '--json')
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert [r['run'] for r in info['runs']] == ['open loop', 'gamma 0.2', 'gamma 0.4']
    assert info['at_layer'] == 3 and info['reference'] > 0
    open_, low, high = info['runs']
    assert open_['edge_rms_vs_open_loop'] == pytest.approx(1.0)
    assert open_['edge_mean_abs_vs_open_loop'] == pytest.approx(1.0)
    assert open_['final_u_edge'] == pytest.approx(250.0)
    # the hot edge: a larger gain takes more power off it and leaves less error
    assert high['final_u_edge'] < low['final_u_edge'] < 250.0
    assert 0 < high['error_pct_at_layer']['edge'] < low['error_pct_at_layer']['edge'] < \
        open_['error_pct_at_layer']['edge']
    assert high['edge_rms_vs_open_loop'] < low['edge_rms_vs_open_loop'] < 1.0
    assert high['edge_mean_abs_vs_open_loop'] < low['edge_mean_abs_vs_open_loop'] < 1.0
    assert 'gamma 0.4: layer 3 (4/4)' in res.stderr                  # progress
    assert json.loads((out / 'tune.json').read_text())['runs'] == info['runs']
    assert (out / 'tune.png').stat().st_size > 10_000
    # each run directory is a run pbf report reads, with the gain it ran
    import yaml
    assert yaml.safe_load((out / 'gamma_0.4' / 'params.yaml').read_text())['silc'][
        'gamma'] == 0.4
    rep = pbf('report', str(out / 'gamma_0.4'), '--compare', str(out / 'open_loop'))
    assert rep.returncode == 0, rep.stderr
    assert (out / 'gamma_0.4' / 'report' / 'index.html').is_file()
    # the same directory again is refused, not overwritten
    one_line_error(pbf('tune', '--layers', '4', '--control-start', '2', '--params',
                       str(fast), '--out', str(out)))


def test_tune_bad_arguments(tmp_path):
    one_line_error(pbf('tune', '--gamma', '0.2,x'))
    one_line_error(pbf('tune', '--gamma', '-0.1'))
    one_line_error(pbf('tune', '--part', 'cube'))
    one_line_error(pbf('tune', '--layers', '0'))
    res = pbf('tune', '--layers', '4', '--control-start', '1', '--at-layer', '4')
    one_line_error(res)
    assert '--at-layer 4 is not one of' in res.stderr
    res = pbf('tune', '--layers', '4')  # the default control start, 10, is after the end
    one_line_error(res)
    assert '--control-start 10 is not before the run' in res.stderr
    one_line_error(pbf('tune', '--params', str(tmp_path / 'missing.yaml')))
    bad = tmp_path / 'bad.yaml'
    bad.write_text('silc: {max_change: -1}\n')
    res = pbf('tune', '--layers', '2', '--control-start', '1', '--params', str(bad), '--out',
              str(tmp_path / 'x'))
    one_line_error(res)
    assert 'max_change' in res.stderr
