"""Tests of pbf_tools.report on synthetic closed- and open-loop run directories."""

import json
from pathlib import Path

from matplotlib import image as mpimg
import numpy as np
from pbf_core import regions, run_files, run_summary
from pbf_core.grid import VoxelGrid
from pbf_core.voxelize import LayerResult, load_layer_npz, save_layer_npz
from pbf_tools import report
import pytest
import yaml

GRID = VoxelGrid(-1.0, -6.0, 0.5, 24, 24)
NUM_LAYERS = 8
START = 3
REF = 40.0


def prism_mask() -> np.ndarray:
    """Triangle, base along y at x = 0, apex at (10, 0), on GRID."""
    c = GRID.centres()
    x, y = c[:, 0], c[:, 1]
    inside = (x >= 0) & (x <= 10) & (np.abs(y) <= 5.0 * (1.0 - x / 10.0))
    return inside.reshape(GRID.ny, GRID.nx)


def make_run(tmp_path: Path, name: str, closed: bool, gammas=None) -> Path:
    """Prism run: hot edges (+10 px) and short tracks (+15 px) in open loop.

    In closed loop the excess halves every layer from ``START`` on and the power
    table drops by the excess times 2 W/px on those voxels.
    """
    run = tmp_path / name
    (run / 'layers').mkdir(parents=True)
    params = {'run': {'part': 'prism', 'layers': NUM_LAYERS, 'control_start': START,
                      'open_loop': not closed},
              'common': {'nominal_power': 250.0}, 'silc': {'gamma': 0.2, 'reference': REF}}
    (run / 'params.yaml').write_text(yaml.safe_dump(params))
    part = prism_mask()
    edge = regions.edge_mask(part)
    short = regions.short_track_mask(part, 90.0)
    rng = np.random.default_rng(1)
    for layer in range(NUM_LAYERS):
        factor = 0.5 ** max(0, layer - START + 1) if closed else 1.0
        excess = factor * (10.0 * edge + 15.0 * short)
        y = np.where(part, REF + excess + rng.normal(0, 0.5, part.shape), np.nan)
        counts = np.where(part, 3, 0).astype(np.uint32)
        save_layer_npz(LayerResult(
            layer=layer, feature='area', unit='px', y_t=np.zeros(3), y_s=y.ravel(),
            counts=counts.ravel(), planned=counts.ravel(), samples_received=500,
            samples_expected=500, grid=GRID), run / 'layers')
        if closed and layer >= START:
            learned = 10.0 * edge + 15.0 * short
            power = np.where(part, 250.0 - 2.0 * learned * (1 - factor), np.nan)
            run_files.save_power_npz(run_files.power_npz_path(run / 'layers', layer),
                                     power.ravel(), layer, GRID, 250.0, 100.0, 300.0, REF,
                                     gamma=(gammas or {}).get(layer, 0.2))
    return run


def assert_not_blank(path: Path) -> None:
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    rgb = img[..., :3].reshape(-1, 3)
    assert float(rgb.std()) > 0.05
    assert len(np.unique(np.round(rgb * 255).astype(np.uint8), axis=0)) > 50


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp('runs')
    return make_run(base, 'closed', True), make_run(base, 'open', False)


def test_default_layers():
    assert report.default_layers(list(range(30)), 10) == [0, 9, 20, 29]
    assert report.default_layers(list(range(8)), 3) == [0, 2, 7]
    assert report.default_layers(list(range(5)), None) == [0, 4]
    assert report.default_layers([], 3) == []


def test_render_single_run(runs):
    closed, _ = runs
    index = report.render_report(closed)
    assert index == closed / 'report' / 'index.html'
    out = index.parent
    expected = ['maps_layer_0.png', 'maps_layer_2.png', 'maps_layer_7.png',
                'regional_avg.png', 'regional_pwr.png', 'avg_all.png', 'avg_edge.png',
                'gain_seen.png']
    for name in expected:
        assert_not_blank(out / name)
        assert f'src="{name}"' in index.read_text()
    text = index.read_text()
    assert '<table>' in text and 'Key numbers' in text and 'gamma' in text
    # the edge power moved under control: its gain is determined and printed
    gain = run_summary.region_gains(json.loads((closed / 'summary.json').read_text()))['edge']
    assert gain['gain'] is not None and gain['gain'] > 0
    assert f'{gain["gain"]:.3g} +- ' in text and '1 - gamma gain = ' in text
    # summary.json written beside and consistent with the maps (as from the bag)
    summary = json.loads((closed / 'summary.json').read_text())
    maps = [(layer, load_layer_npz(closed / 'layers' / f'layer_{layer}.npz').y_s
             .astype(np.float32), load_layer_npz(closed / 'layers' / f'layer_{layer}.npz')
             .counts) for layer in range(NUM_LAYERS)]
    assert run_summary.check_summary_against_maps(summary, maps) < 1e-4
    t = summary['totals']
    assert t['final_u_edge'] < t['final_u_interior']
    assert summary['layers'][0]['y_edge'] > summary['layers'][0]['y_interior'] + 5


def test_render_compare_and_layers(runs):
    closed, open_ = runs
    report.render_report(closed, layers=[0])
    index = report.render_report(closed, open_, layers=[1, 5])
    out = index.parent
    for name in ('maps_layer_1.png', 'maps_layer_5.png', 'avg_all.png', 'avg_edge.png'):
        assert_not_blank(out / name)
    text = index.read_text()
    assert 'edge RMS error reduction vs compared run' in text
    assert 'open (open loop)' in text and 'closed (closed loop from layer 3)' in text
    # with compare the map figure has four panels: wider than the single-run one
    single = mpimg.imread(out / 'maps_layer_0.png')
    double = mpimg.imread(out / 'maps_layer_5.png')
    assert double.shape[1] > 1.5 * single.shape[1]
    # the compared run's summary uses this run's reference; the closed loop wins on edges
    s_closed = run_summary.summarize_run(closed)
    window = s_closed['totals']['window_start']
    s_open = run_summary.summarize_run(open_, reference=REF, window_start=window)
    assert s_open['totals']['window_start'] == window == NUM_LAYERS - 1
    assert s_closed['totals']['rms_error_edge'] < 0.5 * s_open['totals']['rms_error_edge']
    assert 'layers 7 to 7' in text
    # the open loop's hot regions never come within 10 %: said so, not left as '-'
    text = report.render_report(open_).read_text()
    assert text.count('not within 10 % at the last layer (7)') == 4   # but the interior
    assert 'corner (last 10 tracks)' in text


def test_main_ok_and_errors(runs, tmp_path, capsys):
    closed, open_ = runs
    assert report.main([str(closed), '--compare', str(open_), '--layers', '0,7']) == 0
    out = capsys.readouterr()
    assert out.out.strip().endswith('index.html') and out.err == ''

    def one_line_error(argv, code):
        assert report.main(argv) == code
        err = capsys.readouterr().err
        assert err.startswith('pbf report: error:') and err.count('\n') == 1
        assert 'Traceback' not in err
        return err

    assert 'does not exist' in one_line_error([str(tmp_path / 'missing')], 1)
    (tmp_path / 'empty').mkdir()
    assert 'no layer maps' in one_line_error([str(tmp_path / 'empty')], 1)
    assert 'does not exist' in one_line_error(
        [str(closed), '--compare', str(tmp_path / 'missing')], 1)
    assert 'no map of layer' in one_line_error([str(closed), '--layers', '0,99'], 1)
    assert '--layers' in one_line_error([str(closed), '--layers', 'a,b'], 2)
    one_line_error([], 2)
    one_line_error([str(closed), '--bogus'], 2)
    assert report.main(['--help']) == 0
    assert 'usage' in capsys.readouterr().out


def test_a_gain_changed_during_the_build_is_shown(runs, tmp_path):
    closed, _ = runs
    report.render_report(closed)      # the test stands alone (its own summary and report)
    summary = json.loads((closed / 'summary.json').read_text())
    assert {row['gamma'] for row in summary['layers'] if row['has_power_table']} == {0.2}
    assert report.gamma_changes(summary) == []
    assert 'changed during the build' not in (closed / 'report' / 'index.html').read_text()
    changed = make_run(tmp_path, 'changed', True, gammas={6: 0.3, 7: 0.3})
    text = report.render_report(changed).read_text()
    summary = json.loads((changed / 'summary.json').read_text())
    assert [row['gamma'] for row in summary['layers']] == [None] * START + [0.2] * 3 + [0.3] * 2
    assert report.gamma_changes(summary) == [(0.2, 3, 5), (0.3, 6, 7)]
    assert ('learning gain changed during the build (ros2 param set)</th><td>0.2 for the '
            'tables of layers 3-5; 0.3 for the tables of layers 6-7') in text
    # each region's contraction per layer is given for both gains, not params.yaml's alone
    gain = run_summary.region_gains(summary)['edge']['gain']
    assert (f'1 - gamma gain = {1 - 0.2 * gain:.3f} (gamma 0.2) / {1 - 0.3 * gain:.3f} '
            '(gamma 0.3) per layer') in text
    # and the plots against layer mark the first layer built with a table of the new gain
    from matplotlib.figure import Figure
    ax = Figure().subplots()
    report._mark_start(ax, report._Run(changed))
    lines = {line.get_label(): line.get_xdata() for line in ax.get_lines()}
    assert list(lines) == ['control start (layer 3, P-type law)',
                           'gamma 0.3 (tables from layer 6)']
    assert list(lines['gamma 0.3 (tables from layer 6)']) == [6, 6]


def test_a_model_law_run_shows_its_law_and_learned_scales(tmp_path):
    from pbf_core.model_law import ModelLawState
    from pbf_core.silc import SilcState, STATE_FILENAME
    run = make_run(tmp_path, 'model', True)
    params = yaml.safe_load((run / 'params.yaml').read_text())
    params['silc']['law'] = 'model'
    (run / 'params.yaml').write_text(yaml.safe_dump(params))
    history = [{'layer': layer, 'k_own': 0.3 + 0.02 * k, 'k_carried': 1.5 - 0.1 * k,
                'offset': 2.0, 'fit_r': 0.9, 'predicted_rms': None}
               for k, layer in enumerate(range(START - 1, NUM_LAYERS))]
    (run / 'silc_state').mkdir()
    SilcState(law=ModelLawState(k_own=history[-1]['k_own'], history=history)).save(
        run / 'silc_state' / STATE_FILENAME)
    text = report.render_report(run).read_text()
    assert report.law_history(run) == history
    assert ('learning law</th><td>model-based, last scales (map of layer 7): k_own 0.4 px/W, '
            'k_carried 1') in text
    assert 'src="law_scales.png"' in text
    assert_not_blank(run / 'report' / 'law_scales.png')
    from matplotlib.figure import Figure
    ax = Figure().subplots()
    report._mark_start(ax, report._Run(run))
    assert [line.get_label() for line in ax.get_lines()] == [
        'control start (layer 3, model-based law)']
    # a P-type run has neither the figure nor the scales
    closed = make_run(tmp_path, 'p', True)
    text = report.render_report(closed).read_text()
    assert 'learning law</th><td>P-type, gamma 0.2' in text and 'law_scales' not in text
