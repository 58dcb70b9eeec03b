# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""The project's main job, short: ``pbf demo``, its run directory, report and ``pbf replay``.

The demos here use a coarse plant (0.2 mm x 4 layers window) and a few layers so that the
whole file runs in about a minute; the full-length acceptance runs are in
``test_demo_acceptance.py``.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys

import numpy as np
from pbf_core import run_files, run_summary, voxelize
from pbf_tools import bag
import pytest

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / 'tests' / 'golden' / 'prism_3_layers'
FAST = {'sim_plant': {'mesh_size': 0.2, 'window_layers': 4}}


def write_params(path: Path, extra=None) -> Path:
    """Write a --params file for a fast demo."""
    import yaml
    params = dict(FAST)
    params.update(extra or {})
    path.write_text(yaml.safe_dump(params))
    return path


def run_pbf(args, timeout=600.0, **kw) -> subprocess.CompletedProcess:
    """Run ``pbf ARGS`` (the module, so it works with or without the PATH shim)."""
    return subprocess.run([sys.executable, '-m', 'pbf_tools.cli'] + list(args),
                          capture_output=True, text=True, timeout=timeout, **kw)


def leftovers(marker: str) -> list:
    """Return the command lines of live processes that mention ``marker``."""
    out = []
    for pid in os.listdir('/proc'):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode()
            state = Path(f'/proc/{pid}/stat').read_text().split()[2]
        except OSError:
            continue
        if marker in cmd and state != 'Z':
            out.append(cmd)
    return out


@pytest.fixture(scope='module')
def prism_run(tmp_path_factory):
    """Run a 4-layer prism demo with SILC from layer 2."""
    tmp = tmp_path_factory.mktemp('demo')
    run_dir = tmp / 'run'
    res = run_pbf(['demo', '--layers', '4', '--control-start', '2', '--params',
                   str(write_params(tmp / 'fast.yaml')), '--out', str(run_dir)])
    assert res.returncode == 0, res.stdout + res.stderr
    return run_dir, res


def read_maps(bag_dir: Path):
    return [bag.deserialize(m) for m in bag.read_messages(str(bag_dir), ['/pbf/voxel_map'])]


def test_run_directory_is_complete(prism_run):
    run_dir, res = prism_run
    assert res.stdout.strip().splitlines()[-1] == str(run_dir)
    assert 'layer 3 (4 of 4)' in res.stdout
    for name in ('params.yaml', 'summary.json', 'report/index.html', 'bag/metadata.yaml'):
        assert (run_dir / name).is_file(), name
    for layer in range(4):
        assert (run_dir / 'jobs' / f'scan_{layer}.xml').is_file()
        assert (run_dir / 'jobs' / f'scan_{layer}.rtc5').is_file()
        assert (run_dir / 'layers' / f'layer_{layer}.npz').is_file()
    # SILC wrote the tables for layers 1..4 (the one for layer 4 is the build's next table).
    assert [k for k, _ in run_files.list_power_npz(run_dir / 'layers')] == [1, 2, 3, 4]
    # the processes ran with the run's Fast DDS profiles, and Fast DDS read them
    assert (run_dir / 'config' / 'fastdds_profiles.xml').is_file()
    logs = sorted((run_dir / 'logs').glob('*.log'))
    assert len(logs) == 5 and not [p.name for p in logs if 'XMLPARSER' in p.read_text()]


def test_demo_says_how_to_reach_its_nodes(prism_run, tmp_path):
    # Its second line gives the two settings another shell needs: its own domain, and
    # discovery kept on this host (a shell without the second sees only some of the nodes).
    import re
    _, res = prism_run
    lines = res.stdout.splitlines()
    domain = re.search(r'ROS domain (\d+),', lines[0]).group(1)
    assert lines[1] == (f'pbf demo: from another shell: export ROS_DOMAIN_ID={domain} '
                        'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (then e.g. ros2 param set '
                        '/silc gamma 0.25)')
    # and its third which plant it runs: the default, calibrated one
    assert lines[2] == ("pbf demo: plant calibrated to the paper's machine: interior area ~ "
                        'P^3 (PAPER_MACHINE_CURVE)')


def test_bag_holds_every_topic_and_frame(prism_run):
    run_dir, _ = prism_run
    info = bag.bag_info(str(run_dir / 'bag'))
    counts = {t.name: t.count for t in info.topics}
    assert counts['/pbf/job'] == 4 and counts['/pbf/layer_done'] == 4
    assert counts['/pbf/voxel_map'] == 4 and counts['/pbf/power_table'] == 4
    dones = [bag.deserialize(m) for m in bag.read_messages(str(run_dir / 'bag'),
                                                           ['/pbf/layer_done'])]
    assert counts['/pbf/melt_pool'] == sum(d.samples_sent for d in dones)
    import yaml
    meta = yaml.safe_load((run_dir / 'bag' / 'metadata.yaml').read_text())
    assert meta['rosbag2_bagfile_information']['ros_distro'] == 'jazzy'


def test_summary_agrees_with_maps_in_bag(prism_run):
    run_dir, _ = prism_run
    summary = run_summary.read_summary(run_dir / 'summary.json')
    maps = [(m.layer, np.frombuffer(m.values, np.float32), np.frombuffer(m.counts, np.uint32))
            for m in read_maps(run_dir / 'bag')]
    assert len(maps) == 4
    assert run_summary.check_summary_against_maps(summary, maps) <= 1e-4
    # The maps in the bag are the voxelizer's files.
    for layer, values, _ in maps:
        saved = voxelize.load_layer_npz(run_dir / 'layers' / f'layer_{layer}.npz')
        np.testing.assert_allclose(values, saved.y_s.astype(np.float32), equal_nan=True)


def test_report_pngs_are_not_blank(prism_run):
    run_dir, _ = prism_run
    pngs = sorted((run_dir / 'report').glob('*.png'))
    assert len(pngs) >= 5
    import matplotlib.image as mpimg
    for png in pngs:
        img = mpimg.imread(png)
        assert img.std() > 0.05, png
        assert len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 50, png


def test_control_lowers_edge_power(prism_run):
    run_dir, _ = prism_run
    summary = run_summary.read_summary(run_dir / 'summary.json')
    last = summary['layers'][-1]
    assert last['controlled']
    assert last['u_edge'] < last['u_interior'] <= 250.0 + 1e-6
    # every table records the gain that made it (the SILC node's gamma, 0.2)
    tabled = [row for row in summary['layers'] if row['has_power_table']]
    assert tabled and all(row['gamma'] == 0.2 for row in tabled)


def test_replay_notes_a_gain_the_recorded_run_changed(prism_run, tmp_path):
    import shutil
    from pbf_core.run_config import read_run_config
    from pbf_tools.replay import gain_note
    run_dir, _ = prism_run
    config = read_run_config(run_dir)
    assert gain_note(run_dir / 'layers', config) == ''
    layers = tmp_path / 'layers'
    shutil.copytree(run_dir / 'layers', layers)
    last, path = run_files.list_power_npz(layers)[-1]
    table = run_files.load_power_npz(path)
    run_files.save_power_npz(path, table.power, last, table.grid, table.nominal_power,
                             table.min_power, table.max_power, table.reference, gamma=0.25)
    note = gain_note(layers, config)
    assert note.startswith('the recorded tables were made with gamma 0.2, 0.25 ')
    assert 'this replay uses 0.2' in note


def test_replay_reproduces_maps_and_tables(prism_run, tmp_path):
    run_dir, _ = prism_run
    res = run_pbf(['replay', str(run_dir / 'bag'), '--out', str(tmp_path / 'replay')])
    assert res.returncode == 0, res.stdout + res.stderr
    import json
    report = json.loads((tmp_path / 'replay' / 'replay.json').read_text())
    assert report['ok'] and len(report['layers']) == 4
    assert report['largest_difference'] <= 1e-4
    assert all('map' in row and 'table' in row for row in report['layers'])


def test_offline_loop_gives_the_demos_jobs_maps_and_tables(prism_run, tmp_path):
    # pbf tune's loop (pbf_core.loop, one process, no ROS) with the demo's params.yaml
    # writes the same job files and computes the same maps and tables as the four nodes.
    import io
    from pbf_core.run_config import read_run_config
    from pbf_tools import tune
    run_dir, _ = prism_run
    offline = tmp_path / 'offline'
    summary = tune.run_offline(read_run_config(run_dir), offline, 'offline', out=io.StringIO())
    assert [row['layer'] for row in summary['layers']] == [0, 1, 2, 3]
    for layer in range(4):
        name = f'scan_{layer}.xml'
        assert (offline / 'jobs' / name).read_bytes() == (run_dir / 'jobs' / name).read_bytes()
        a = voxelize.load_layer_npz(run_dir / 'layers' / f'layer_{layer}.npz')
        b = voxelize.load_layer_npz(offline / 'layers' / f'layer_{layer}.npz')
        assert np.array_equal(a.counts, b.counts)
        assert np.nanmax(np.abs(a.y_s - b.y_s)) <= 1e-6
    for layer in range(1, 5):
        a = run_files.load_power_npz(run_dir / 'layers' / f'power_{layer}.npz')
        b = run_files.load_power_npz(offline / 'layers' / f'power_{layer}.npz')
        assert np.max(np.abs(a.power - b.power)) <= 1e-6
    assert summary['reference'] == pytest.approx(run_summary.read_summary(
        run_dir / 'summary.json')['reference'], abs=1e-9)


def test_golden_bag_replay_keeps_its_tables(tmp_path):
    res = run_pbf(['replay', str(GOLDEN / 'bag'), '--out', str(tmp_path / 'golden')])
    assert res.returncode == 0, res.stdout + res.stderr
    import json
    report = json.loads((tmp_path / 'golden' / 'replay.json').read_text())
    assert report['ok'] and report['largest_difference'] <= 1e-4
    assert [row['layer'] for row in report['layers']] == [0, 1, 2]
    # Control starts at layer 1: the recorded tables are learned, not nominal.
    tables = [bag.deserialize(m) for m in bag.read_messages(str(GOLDEN / 'bag'),
                                                            ['/pbf/power_table'])]
    assert any(np.nanmin(np.frombuffer(t.power, np.float32)) < 249.0 for t in tables)


def demo_hit_after_two_layers(tmp_path: Path, run_dir: Path, hit, layers: int = 30,
                              args=()) -> tuple:
    """Run a fast demo, call ``hit(proc, output)`` after two layers; return (code, output)."""
    proc = subprocess.Popen(
        [sys.executable, '-m', 'pbf_tools.cli', 'demo', '--layers', str(layers), '--params',
         str(write_params(tmp_path / 'fast.yaml')), '--out', str(run_dir), *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith(f'layer 1 (2 of {layers})'):
                hit(proc, ''.join(lines))
                break
        else:
            pytest.fail('demo ended before two layers were done: ' + ''.join(lines))
        rest, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, ''.join(lines) + rest


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGHUP], ids=['ctrl_c', 'hangup'])
def test_ctrl_c_leaves_no_process_and_a_readable_bag(tmp_path, sig):
    # SIGHUP (the terminal or the ssh session closed) is a stop request like Ctrl-C; left at
    # its default it ended the demo at once and left the five node processes building.
    run_dir = tmp_path / 'interrupted'
    code, out = demo_hit_after_two_layers(tmp_path, run_dir,
                                          lambda proc, _: proc.send_signal(sig))
    assert code == 130, out
    assert 'interrupted' in out.split('layer 1 (2 of 30)', 1)[1]
    assert leftovers(str(run_dir)) == []
    bag.check_bag(str(run_dir / 'bag'))
    info = bag.bag_info(str(run_dir / 'bag'))
    assert {t.name for t in info.topics} >= {'/pbf/job', '/pbf/melt_pool'}
    assert (run_dir / 'report' / 'index.html').is_file()
    # every node stopped on the demo's SIGINT, wherever it was, with its one line
    for name in ('silc', 'voxelizer', 'sim_plant', 'scanner_bridge'):
        text = (run_dir / 'logs' / f'{name}.log').read_text()
        assert 'Traceback' not in text, text
        assert text.count('stopped (SIGINT): ') == 1, text


def test_a_killed_demo_leaves_no_process_behind(tmp_path):
    # SIGKILL (OOM killer, a CI timeout) cannot be handled: the processes get SIGTERM from
    # the kernel when the demo dies (pbf_tools.orphans), stop as on `kill` and the
    # recorder closes the bag.
    import time
    run_dir = tmp_path / 'killed'
    code, out = demo_hit_after_two_layers(tmp_path, run_dir, lambda proc, _: proc.kill())
    assert code == -signal.SIGKILL, out
    deadline = time.monotonic() + 30.0
    while leftovers(str(run_dir)) and time.monotonic() < deadline:
        time.sleep(0.1)  # polling processes this test does not own, bounded
    assert leftovers(str(run_dir)) == []
    bag.check_bag(str(run_dir / 'bag'))
    assert bag.bag_info(str(run_dir / 'bag')).message_count > 0


def test_two_demos_at_once_do_not_cross_talk(tmp_path):
    # Two demos of the same part run side by side: each on a domain of its own, and each
    # one's bag, maps and layer ends hold its own frames only (a shared domain would show as
    # twice the frames, since both plants publish the same /pbf/melt_pool).
    import re
    params = str(write_params(tmp_path / 'fast.yaml'))
    procs = [subprocess.Popen([sys.executable, '-m', 'pbf_tools.cli', 'demo', '--layers', '3',
                               '--control-start', '1', '--params', params, '--out',
                               str(tmp_path / f'run_{k}')],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for k in range(2)]
    outs = []
    try:
        for proc in procs:
            outs.append(proc.communicate(timeout=600)[0])
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    assert [p.returncode for p in procs] == [0, 0], outs
    domains = [re.search(r'ROS domain (\d+),', out).group(1) for out in outs]
    assert domains[0] != domains[1]
    for k in range(2):
        run_dir = tmp_path / f'run_{k}'
        summary = run_summary.read_summary(run_dir / 'summary.json')
        assert [(r['samples_received'], r['samples_expected']) for r in summary['layers']] \
            == [(r['samples_expected'], r['samples_expected']) for r in summary['layers']]
        info = bag.bag_info(str(run_dir / 'bag'))
        counts = {t.name: t.count for t in info.topics}
        assert counts['/pbf/job'] == 3 and counts['/pbf/voxel_map'] == 3
        assert counts['/pbf/melt_pool'] == sum(r['samples_expected'] for r in summary['layers'])


def test_a_node_that_dies_stops_the_demo_with_its_log_tail(tmp_path):
    # The plant is killed (SIGKILL, as a crash) in the middle of a build: the demo stops,
    # says which node died and shows its log tail, leaves no process and a readable bag.
    run_dir = tmp_path / 'crashed'
    marker = str(run_dir / 'config' / 'sim_plant.yaml').encode()

    def kill_plant(proc, _) -> None:
        for pid in pids_of(marker):
            os.kill(pid, signal.SIGKILL)

    code, out = demo_hit_after_two_layers(tmp_path, run_dir, kill_plant)
    assert code == 1, out
    assert 'sim_plant exited with code' in out
    assert f'last lines of {run_dir / "logs" / "sim_plant.log"}' in out
    assert leftovers(str(run_dir)) == []
    info = bag.bag_info(str(run_dir / 'bag'))
    assert {t.name for t in info.topics} >= {'/pbf/job', '/pbf/melt_pool'}


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f'/proc/{pid}/cmdline').read_bytes()
    except OSError:
        return b''


def pids_of(marker: bytes) -> list:
    """Return the pids whose command line holds ``marker`` (at least one, or fail)."""
    pids = [int(pid) for pid in os.listdir('/proc')
            if pid.isdigit() and marker in _cmdline(int(pid))]
    assert pids, f'no process with {marker!r} in its command line'
    return pids


def test_replay_re_applies_a_gain_changed_during_the_build(tmp_path):
    # `ros2 param set /silc gamma 0.5` from another shell while the build runs (the plant
    # paused meanwhile, so that the change lands before the build's end whatever the
    # discovery takes). The bag's /parameter_events hold it; a replay sets it again before
    # the layer it first took effect on and gives the recorded tables; without it the
    # tables differ from that layer's table on.
    import json
    import re
    from pbf_tools.ros2cli.testing import ros2_cmd
    run_dir = tmp_path / 'tuned'
    marker = str(run_dir / 'config' / 'sim_plant.yaml').encode()
    said = {}

    def set_gain(proc, out: str) -> None:
        domain = re.search(r'export ROS_DOMAIN_ID=(\d+) ', out).group(1)
        env = dict(os.environ, ROS_DOMAIN_ID=domain, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
        plant = pids_of(marker)
        for pid in plant:
            os.kill(pid, signal.SIGSTOP)
        try:
            said['set'] = subprocess.run(ros2_cmd('param', 'set', '/silc', 'gamma', '0.5'),
                                         env=env, capture_output=True, text=True, timeout=60)
        finally:
            for pid in plant:
                os.kill(pid, signal.SIGCONT)

    code, out = demo_hit_after_two_layers(tmp_path, run_dir, set_gain, layers=6,
                                          args=('--control-start', '1'))
    assert code == 0, out
    assert said['set'].stdout.strip() == 'Set parameter successful', said['set']
    # the run's power files say which table the new gain made first (map `first` -> table
    # `first + 1`); the demo paused after two maps, so it is one of the later ones
    gains = {layer: run_files.load_power_npz(path).gamma
             for layer, path in run_files.list_power_npz(run_dir / 'layers')}
    first = min(layer for layer, g in gains.items() if g == 0.5) - 1
    assert 1 <= first <= 5 and all(g == 0.2 for k, g in gains.items() if k <= first)
    info = bag.bag_info(str(run_dir / 'bag'))
    assert '/parameter_events' in {t.name for t in info.topics}

    res = run_pbf(['replay', str(run_dir / 'bag'), '--out', str(tmp_path / 'again')])
    assert res.returncode == 0, res.stdout + res.stderr
    assert ('pbf replay: re-applying the parameter changes made during the build: '
            f'/silc gamma 0.5 from layer {first} (') in res.stdout
    assert f'layer {first}: set /silc gamma 0.5' in res.stdout
    report = json.loads((tmp_path / 'again' / 'replay.json').read_text())
    assert report['ok'] and report['largest_difference'] <= 1e-4
    assert report['live_changes_applied'] == [f'/silc gamma 0.5 from layer {first}']

    res = run_pbf(['replay', str(run_dir / 'bag'), '--out', str(tmp_path / 'without'),
                   '--live-changes', 'ignore'])
    assert res.returncode == 1, res.stdout + res.stderr
    assert 'this replay keeps its own values' in res.stdout
    rows = json.loads((tmp_path / 'without' / 'replay.json').read_text())['layers']
    table = {row['layer']: row['table'] for row in rows}
    assert all(table[k] <= 1e-4 for k in table if k < first), table
    assert all(table[k] > 1e-2 for k in table if k >= first), table


def test_half_ellipsoid_report_renders(tmp_path):
    run_dir = tmp_path / 'ellipsoid'
    res = run_pbf(['demo', '--part', 'half_ellipsoid', '--layers', '2', '--control-start',
                   '1', '--params', str(write_params(tmp_path / 'fast.yaml')), '--out',
                   str(run_dir)])
    assert res.returncode == 0, res.stdout + res.stderr
    pngs = list((run_dir / 'report').glob('*.png'))
    assert len(pngs) >= 5
    import matplotlib.image as mpimg
    assert all(mpimg.imread(p).std() > 0.05 for p in pngs)


def ring_stl(path: Path) -> Path:
    """Write an 8 mm ring (3 mm hole), 1 mm high, at x 16..24, y 26..34 mm."""
    import trimesh
    mesh = trimesh.creation.annulus(r_min=1.5, r_max=4.0, height=1.0)
    mesh.apply_translation([20.0, 30.0, 0.5])
    mesh.export(str(path))
    return path


def test_demo_builds_a_user_stl_part_and_keeps_a_copy(tmp_path):
    # `pbf demo --part FILE.stl` with a path relative to the current directory: the run
    # directory keeps a copy of the STL, and params.yaml and every node's file name it, so
    # the run reruns and reports from anywhere, and after the user's file is gone.
    src = tmp_path / 'cad'
    src.mkdir()
    original = ring_stl(src / 'ring.stl')
    run_dir = tmp_path / 'run'
    res = run_pbf(['demo', '--part', 'ring.stl', '--layers', '3', '--control-start', '1',
                   '--params', str(write_params(tmp_path / 'fast.yaml')), '--out',
                   str(run_dir)], cwd=src)
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.strip().splitlines()[-1] == str(run_dir)
    import yaml
    copy = run_dir / 'part' / 'ring.stl'
    assert copy.read_bytes() == original.read_bytes()
    params = yaml.safe_load((run_dir / 'params.yaml').read_text())
    assert params['run']['part'] == str(copy)
    bridge = yaml.safe_load((run_dir / 'config' / 'scanner_bridge.yaml').read_text())
    assert bridge['scanner_bridge']['ros__parameters']['part'] == str(copy)
    summary = run_summary.read_summary(run_dir / 'summary.json')
    assert [row['layer'] for row in summary['layers']] == [0, 1, 2]
    # the ring's 43 mm^2 is 173 voxels of 0.25 mm^2; boundary voxels with a sample add more
    assert all(170 <= row['n_part'] <= 215 for row in summary['layers'])
    assert all(row['n_corner'] > 0 for row in summary['layers'])
    layer = voxelize.load_layer_npz(run_dir / 'layers' / 'layer_2.npz')
    grid = layer.grid
    ix = int((20.0 - grid.origin_x) // grid.voxel_size)
    iy = int((30.0 - grid.origin_y) // grid.voxel_size)
    assert np.asarray(layer.counts).reshape(grid.ny, grid.nx)[iy, ix] == 0  # the hole
    # gone: the user's file; moved: the run directory. The report still finds its part.
    original.unlink()
    moved = tmp_path / 'moved'
    run_dir.rename(moved)
    assert run_files.load_run(moved).part is not None
    rep = run_pbf(['report', str(moved)], timeout=300, cwd=tmp_path)
    assert rep.returncode == 0, rep.stderr
    assert (moved / 'report' / 'regional_avg.png').is_file()
    # and its bag replays (params.yaml names the copy at the old place: the copy beside it
    # is used), as does a rerun from its params.yaml, which pins that copy again
    rep = run_pbf(['replay', str(moved / 'bag'), '--out', str(tmp_path / 'replayed')],
                  cwd=tmp_path)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    import argparse
    from pbf_tools import demo
    rerun = demo.build_params(argparse.Namespace(
        params=str(moved / 'params.yaml'), part=None, layers=None, control_start=None,
        open_loop=False))
    assert rerun.part == str(moved / 'part' / 'ring.stl')


def test_a_params_files_stl_path_is_relative_to_that_file(tmp_path, monkeypatch):
    import argparse
    from pbf_tools import demo
    folder = tmp_path / 'job'
    folder.mkdir()
    ring_stl(folder / 'ring.stl')
    (folder / 'params.yaml').write_text('run: {part: ring.stl}\n')
    monkeypatch.chdir(tmp_path)
    args = argparse.Namespace(params=str(folder / 'params.yaml'), part=None, layers=None,
                              control_start=None, open_loop=False)
    assert demo.build_params(args).part == str(folder / 'ring.stl')
    args.part = 'job/ring.stl'  # an option is relative to the current directory
    assert demo.build_params(args).part == str(folder / 'ring.stl')
    args.part = 'ring.stl'
    with pytest.raises(demo.DemoError, match='existing STL file'):
        demo.build_params(args)
    # the ring is 1 mm high: 25 layers, which the default of 30 becomes; asked for, 30 fail
    args.part = 'job/ring.stl'
    assert demo.build_params(args).layers == 25
    args.layers = 30
    with pytest.raises(demo.DemoError, match='the part has 25 layers'):
        demo.build_params(args)


def test_params_name_the_calibrated_plant_and_refuse_a_constant_absorptivity_under_it(
        tmp_path):
    import argparse
    from pbf_core import plant
    from pbf_tools import demo

    def params(text=None):
        path = None
        if text is not None:
            path = tmp_path / 'p.yaml'
            path.write_text(text)
        return demo.build_params(argparse.Namespace(
            params=path and str(path), part=None, layers=None, control_start=None,
            open_loop=False))

    curve = plant.format_absorptivity_curve(plant.PAPER_MACHINE_CURVE)
    # written out, so that a run's params.yaml names the plant it ran
    assert params().section('sim_plant') == {'absorptivity_curve': curve}
    seeded = params('sim_plant: {seed: 3}\n').section('sim_plant')
    assert seeded == {'seed': 3, 'absorptivity_curve': curve}
    bare = params("sim_plant: {absorptivity_curve: '', absorptivity: 0.4}\n").section(
        'sim_plant')
    assert bare == {'absorptivity_curve': '', 'absorptivity': 0.4}
    with pytest.raises(demo.DemoError, match="absorptivity 0.4 needs absorptivity_curve: ''"):
        params('sim_plant: {absorptivity: 0.4}\n')
    # a replay runs no plant: its section is left as given
    replayed = demo.build_params(argparse.Namespace(
        params=str(tmp_path / 'p.yaml'), part=None, layers=None, control_start=None,
        open_loop=False), plant=False)
    assert replayed.section('sim_plant') == {'absorptivity': 0.4}


def test_bad_arguments_fail_in_one_line(tmp_path):
    garbage = tmp_path / 'garbage.stl'
    garbage.write_text('not a mesh\n')
    expected = {
        ('demo', '--part', 'nonsense'): '--part must be prism, half_ellipsoid or an existing '
                                        'STL file, got ' + repr('nonsense'),
        ('demo', '--layers', '0'): '--layers must be an integer >= 1, got 0',
        ('demo', '--params', str(tmp_path / 'missing.yaml')): 'cannot read --params',
        ('replay', str(tmp_path / 'nobag'), '--out', str(tmp_path / 'x')): 'no such bag',
        # refused before any process starts, not found out by a node or a timeout
        ('demo', '--part', str(garbage)): f'--part: cannot load {garbage}: ',
        ('demo', '--layers', '51'): '--layers 51: the part has 50 layers (2 mm at 0.04 mm)',
        ('demo', '--control-start', '30'): '--control-start 30 is not before the run',
    }
    for args, message in expected.items():
        res = run_pbf(list(args) + ['--out', str(tmp_path / 'never')] if args[0] == 'demo'
                      else list(args), timeout=60)
        assert res.returncode == 2, (args, res.stdout, res.stderr)
        assert 'Traceback' not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert message in res.stderr, (args, res.stderr)
    assert not (tmp_path / 'never').exists()
    # an open-loop run may name any control start (it is not used)
    from pbf_tools import demo
    import argparse
    params = demo.build_params(argparse.Namespace(params=None, part=None, layers=5,
                                                  control_start=10, open_loop=True))
    assert params.control_start == 10


def test_progress_line_names_a_layer_with_missing_frames():
    from pbf_core.grid import VoxelGrid
    from pbf_tools.conversions import voxel_map_msg
    from pbf_tools.demo import progress_line
    grid = VoxelGrid(0.0, 0.0, 0.5, 9, 9)
    values = np.full(81, 40.0)
    values.reshape(9, 9)[0, :] = 50.0                  # one hot edge row
    counts = np.full(81, 5, dtype=np.uint32)
    full = voxel_map_msg(4, grid, values, counts, 405, 405)
    line = progress_line(full, 10, 25.0, 40.0)
    # 32 edge voxels, one row of 9 hot among them: (9 * 50 + 23 * 40) / 32 = 42.8 px
    assert line == ('layer 4 (5 of 10) | elapsed 0:25 | eta 0:25 | edge err +7.0 %, interior err '
                    '+0.0 % (y_d 40.0 px)')
    short = voxel_map_msg(4, grid, values, counts, 300, 405)
    assert progress_line(short, 10, 25.0, None) == (
        'layer 4 (5 of 10) | elapsed 0:25 | eta 0:25 | edge 42.8 px, interior 40.0 px | only '
        '300/405 frames (see logs/voxelizer.log)')


def test_progress_line_shows_the_short_track_region_given_the_hatch():
    from pbf_core.grid import VoxelGrid
    from pbf_tools.conversions import voxel_map_msg
    from pbf_tools.demo import progress_line
    # a right triangle hatched along y: column ix holds 9 - ix voxels, so the last third of
    # the columns (chords 1-3 of 9) is the short-track region, here 6 voxels at 52 px
    grid = VoxelGrid(0.0, 0.0, 0.5, 9, 9)
    values = np.full((9, 9), np.nan)
    counts = np.zeros((9, 9), dtype=np.uint32)
    for ix in range(9):
        values[:9 - ix, ix] = 52.0 if ix >= 6 else 40.0
        counts[:9 - ix, ix] = 3
    msg = voxel_map_msg(0, grid, values.ravel(), counts.ravel(), 100, 100)
    line = progress_line(msg, 2, 1.0, 40.0, hatch_angle=90.0)
    assert '| edge err ' in line and ', short err +30.0 %, interior err ' in line
    # hatched along x without the three shortest rows: no chord is at most a third of the
    # longest, the short-track region is empty and shows as '-'
    values[6:, :] = np.nan
    counts[6:, :] = 0
    msg = voxel_map_msg(0, grid, values.ravel(), counts.ravel(), 100, 100)
    assert ', short -, interior ' in progress_line(msg, 2, 1.0, None, hatch_angle=0.0)


def test_progress_line_shows_the_corner_given_its_width():
    from pbf_core.grid import VoxelGrid
    from pbf_tools.conversions import voxel_map_msg
    from pbf_tools.demo import progress_line
    # the right triangle again, tracks along y following along +x: its far side is x = 9
    # voxels, and a corner 2 voxels wide is columns 7 and 8 (3 voxels), here at 60 px;
    # the short-track region (columns 6-8, 6 voxels) then averages 56 px
    grid = VoxelGrid(0.0, 0.0, 0.5, 9, 9)
    values = np.full((9, 9), np.nan)
    counts = np.zeros((9, 9), dtype=np.uint32)
    for ix in range(9):
        values[:9 - ix, ix] = 60.0 if ix >= 7 else 52.0 if ix == 6 else 40.0
        counts[:9 - ix, ix] = 3
    msg = voxel_map_msg(0, grid, values.ravel(), counts.ravel(), 100, 100)
    line = progress_line(msg, 2, 1.0, 40.0, hatch_angle=90.0, corner=2.0)
    assert ', short err +40.0 %, corner err +50.0 %, interior err ' in line
    # a far side given at x = 8 voxels moves the band to columns 6-8: the short region
    assert ', corner err +40.0 %, ' in progress_line(msg, 2, 1.0, 40.0, hatch_angle=90.0,
                                                     corner=2.0, far=8.0)
    # without the hatch there is no corner either
    assert 'corner' not in progress_line(msg, 2, 1.0, 40.0, corner=2.0)


def test_a_model_law_build_replays_to_its_tables(tmp_path):
    # `pbf demo --law model`: the SILC node plans each next layer, builds its control model
    # in the background and learns the scales; a replay into a fresh SILC node (the same
    # params.yaml) gives the recorded tables
    import json
    run_dir = tmp_path / 'model'
    res = run_pbf(['demo', '--layers', '5', '--control-start', '2', '--law', 'model',
                   '--params', str(write_params(tmp_path / 'fast.yaml')), '--out',
                   str(run_dir)])
    assert res.returncode == 0, res.stdout + res.stderr
    tables = [run_files.load_power_npz(p) for _, p in run_files.list_power_npz(
        run_dir / 'layers')]
    assert [t.law for t in tables] == ['model'] * 5
    assert all(t.k_own > 0 and t.k_carried >= 0 for t in tables[1:])
    assert np.ptp(tables[-1].filled()) > 1.0                 # it learned a spatial table
    log = (run_dir / 'logs' / 'silc.log').read_text()
    assert 'model law: k_own' in log and 'P-type step' not in log
    res = run_pbf(['replay', str(run_dir / 'bag'), '--out', str(tmp_path / 'replay')])
    assert res.returncode == 0, res.stdout + res.stderr
    report = json.loads((tmp_path / 'replay' / 'replay.json').read_text())
    assert report['ok'] and report['largest_difference'] <= 1e-4
