# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""The loop across two hosts and through faults: lossy link, link down, killed nodes, full disk.

The hosts are network namespaces joined by a veth link (:class:`pbf_tools.netns.SplitNetwork`,
root only: these tests are skipped elsewhere, with the reason). The uninterrupted one-host run
each faulty run must equal is the in-process loop of the run's own parameters
(``conftest.offline_of``; ``test_offline_loop_reproduces_the_prism_demo`` checks it against
the one-host demo: the same maps, tables and job bytes).

* ``conftest.split_prism``, the prism's 30 layers split over the two hosts with 5 % of the
  link's packets dropped and each node killed with SIGKILL in the middle of a layer and
  restarted by the demo's supervisor: no frame lost, the same maps, tables and job files,
  each job written once, each host with its own folder;
* the link down for 3 s in the middle of a layer whose frames cross it (a short run, the
  voxelizer on the controller): the build goes on, each layer's map complete or saying how
  many frames it lacks, SILC learning only where the map measured, nothing hangs;
* the run directory's disk full (a small tmpfs, one host): a one-line error, the files
  written before intact, no layer run without its job file.
"""

import hashlib
import json
import os
from pathlib import Path
import subprocess
import sys
import time

import numpy as np
from pbf_core import jobfile, run_files
from pbf_core.silc import SilcState
from pbf_tools import bag, netns
import pytest
import yaml

pytestmark = pytest.mark.ros

NETNS = netns.unavailable_reason()
needs_netns = pytest.mark.skipif(NETNS is not None, reason=f'split hosts: {NETNS}')
ROOT_ONLY = pytest.mark.skipif(os.geteuid() != 0, reason='a tmpfs mount needs root')

LAYERS = 4
"""Layers of the short runs."""

FAST = {'sim_plant': {'mesh_size': 0.2, 'window_layers': 4}}
"""A coarse plant for the short runs."""

def demo_command(out: Path, *args: str, params=None):
    """Return ``pbf demo`` of a short run (four fast layers, SILC from layer 1) into ``out``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.parent / f'{out.name}.yaml'
    sections = {k: dict(v) for k, v in FAST.items()}
    for name, values in (params or {}).items():
        sections.setdefault(name, {}).update(values)
    path.write_text(yaml.safe_dump(sections))
    return [sys.executable, '-m', 'pbf_tools.cli', 'demo', '--layers', str(LAYERS),
            '--control-start', '1', '--params', str(path), '--out', str(out), *args]


def tables(run_dir: Path) -> dict:
    return {layer: run_files.load_power_npz(p).power
            for layer, p in run_files.list_power_npz(Path(run_dir) / 'layers')}


def largest_difference(a: dict, b: dict) -> float:
    assert sorted(a) == sorted(b) and a
    return max(float(np.nanmax(np.abs(a[k] - b[k]))) for k in a)


def bag_frames(run_dir: Path):
    """Return ({layer: {sample: first receive stamp [s]}}, {layer: LayerDone.samples_sent})."""
    frames, sent = {}, {}
    for m in bag.read_messages(str(run_dir / 'bag'), ['/pbf/melt_pool', '/pbf/layer_done']):
        msg = bag.deserialize(m)
        if m.topic == '/pbf/melt_pool':
            frames.setdefault(msg.layer, {}).setdefault(msg.sample, m.timestamp * 1e-9)
        else:
            sent[msg.layer] = msg.samples_sent
    return frames, sent


def map_times(faults: dict) -> dict:
    return {e['layer']: e['t'] for e in faults['events'] if e['event'] == 'map'}


@pytest.fixture(scope='module')
def split_run(split_prism):
    """Return the split prism run's directory, faults.json and bag frames."""
    faults = json.loads((split_prism / 'faults.json').read_text())
    return split_prism, faults, bag_frames(split_prism)


@pytest.fixture
def split_network():
    """Give a test a split network of its own; removed afterwards, even on failure."""
    net = netns.SplitNetwork(f't{os.getpid() % 10 ** 6}')
    try:
        yield net.create()
    finally:
        net.destroy()
        assert not any((netns.NETNS_DIR / h.netns).exists() for h in net.hosts.values())


@needs_netns
def test_split_network_carries_udp_drops_packets_and_hides_folders(split_network, tmp_path):
    net = split_network
    machine, controller = net.hosts['machine'], net.hosts['controller']
    # Each end learns the other's address before the loss starts: the loss drops ARP too,
    # and the burst's first packets would wait for a repeated ARP request (and overflow its
    # queue) on the sender, before the rule counts them.
    import time
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        subprocess.run(['ip', 'netns', 'exec', machine.netns, sys.executable, '-c',
                        'import socket\n'
                        's = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n'
                        f's.sendto(b"arp", ("{controller.address}", 47112))\n'],
                       check=True, timeout=60)
        neigh = subprocess.run(['ip', '-n', machine.netns, 'neigh', 'show', controller.address],
                               capture_output=True, text=True, timeout=30).stdout
        if 'lladdr' in neigh:
            break
    assert 'lladdr' in neigh, neigh
    net.set_loss(20)
    receiver = subprocess.Popen(
        ['ip', 'netns', 'exec', controller.netns, sys.executable, '-c',
         'import socket, sys\n'
         's = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("", 47111))\n'
         's.settimeout(3.0); n = 0\n'
         'print("ready", flush=True)\n'
         'try:\n'
         '    while True:\n'
         '        s.recv(100); n += 1\n'
         'except socket.timeout:\n'
         '    print(n)\n'], stdout=subprocess.PIPE, text=True)
    assert receiver.stdout.readline().strip() == 'ready'
    subprocess.run(['ip', 'netns', 'exec', machine.netns, sys.executable, '-c',
                    'import socket, time\n'
                    's = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n'
                    'for i in range(2000):\n'
                    f'    s.sendto(b"x", ("{controller.address}", 47111))\n'
                    '    time.sleep(0.0002) if i % 50 == 0 else None\n'], check=True,
                   timeout=60)
    received = int(receiver.communicate(timeout=30)[0].strip())
    counts = net.counters()['controller']
    assert counts['dropped'] + counts['passed'] >= 2000
    assert counts['passed'] >= received and 0.1 < counts['dropped'] / 2000 < 0.3
    # A process on a host cannot see the folder hidden from it, nor write there.
    other = tmp_path / 'controller'
    other.mkdir()
    (other / 'state.json').write_text('{}')
    cmd = net.command('machine', ['sh', '-c', f'ls -A {other}; touch {other}/x || echo denied'],
                      hide=[other])
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    assert res.stdout.split() == ['denied'], res.stdout + res.stderr
    assert (other / 'state.json').is_file() and not (other / 'x').exists()


def test_lossy_link_loses_no_frame_and_changes_no_map(split_run, offline_of):
    run_dir, faults, (frames, sent) = split_run
    link = faults['link']
    dropped = sum(h['dropped'] for h in link.values())
    passed = sum(h['passed'] for h in link.values())
    assert faults['link_loss'] == 5.0 and 0.03 < dropped / (dropped + passed) < 0.07, link
    # Every frame the plant sent is in the bag recorded on the other host, and in the maps.
    assert {k: len(v) for k, v in frames.items()} == sent and sorted(sent) == list(range(30))
    summary = json.loads((run_dir / 'summary.json').read_text())
    assert all(r['samples_received'] == r['samples_expected'] == sent[r['layer']]
               for r in summary['layers'])
    reference = offline_of(run_dir)
    for layer in range(30):
        a = np.load(run_dir / 'layers' / f'layer_{layer}.npz')['y_s']
        b = np.load(reference / 'layers' / f'layer_{layer}.npz')['y_s']
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def test_each_host_has_a_folder_of_its_own(split_run):
    run_dir = split_run[0]
    # The machine has its jobs, maps and states, the controller the tables, SILC's state,
    # the maps as received and the bag; every node's parameter file names folders of its
    # own host only, and no process there sees the other host's folder.
    for host, nodes in (('machine', ('scanner_bridge', 'sim_plant', 'voxelizer')),
                        ('controller', ('silc',))):
        home = run_dir / 'hosts' / host
        for node in nodes:
            values = yaml.safe_load((home / 'config' / f'{node}.yaml').read_text())
            dirs = [v for k, v in values[node]['ros__parameters'].items()
                    if k.endswith('_dir')]
            assert dirs and all(Path(d).is_relative_to(home) for d in dirs), (node, dirs)
    assert sorted(p.name for p in (run_dir / 'hosts').iterdir()) == ['controller', 'machine']
    assert len(list((run_dir / 'hosts' / 'machine' / 'jobs').glob('scan_*.xml'))) == 30
    assert not (run_dir / 'hosts' / 'controller' / 'jobs').exists()
    assert not list((run_dir / 'hosts' / 'machine').glob('layers/power_*.npz'))
    assert (run_dir / 'bag').resolve() == (run_dir / 'hosts' / 'controller' / 'bag').resolve()


def test_each_node_killed_mid_layer_is_restarted_and_loses_nothing(split_run, offline_of):
    run_dir, faults, (frames, _) = split_run
    kills = {d['node']: d['layer'] for d in faults['drills']}
    assert sorted(kills) == ['scanner_bridge', 'silc', 'sim_plant', 'voxelizer']
    assert faults['restarts'] == {node: 1 for node in kills}
    maps = map_times(faults)
    for drill in faults['drills']:
        layer = drill['layer']
        assert drill['done'] and maps[layer - 1] < drill['t_fault'] < maps[layer], drill
        # In the middle of the layer: the bag, on the other host, has frames of it received
        # before the kill and after it.
        t_kill = faults['wall_t0'] + drill['t_fault']
        stamps = np.array(list(frames[layer].values()))
        assert (stamps < t_kill).any() and (stamps > t_kill).any(), drill
    logs = run_dir / 'logs'
    plant = (logs / 'sim_plant.log').read_text()
    voxelizer = (logs / 'voxelizer.log').read_text()
    assert f'next layer {kills["sim_plant"]}' in plant        # the layer run again
    # The restarted voxelizer missed frames of its layer and got them from the plant again.
    assert any(f'layer {kills["voxelizer"]}: ' in line and 'frames sent again on request'
               in line for line in plant.splitlines())
    assert 'asked the source for them again' in voxelizer
    assert 'resumed from' in (logs / 'silc.log').read_text()
    # The tables and job files of the uninterrupted run, each job written once and whole.
    reference = offline_of(run_dir)
    assert largest_difference(tables(run_dir), tables(reference)) <= 1e-4
    jobs = run_dir / 'hosts' / 'machine' / 'jobs'
    for layer in range(30):
        name = f'scan_{layer}.xml'
        assert (jobs / name).read_bytes() == (reference / 'jobs' / name).read_bytes(), name
    bridge = (logs / 'scanner_bridge.log').read_text()
    written = [line.split('layer ')[1].split(':')[0] for line in bridge.splitlines()
               if '.xml written' in line]
    assert written == [str(k) for k in range(30)]
    assert '.xml published again' in bridge
    assert not [p for p in jobs.iterdir() if p.name.startswith('.')]


@needs_netns
def test_link_down_in_the_middle_of_a_layer_neither_hangs_nor_invents_data(tmp_path,
                                                                          offline_of):
    # The voxelizer on the controller: the frames cross the link, and the job's bytes too.
    # The plant paced at the camera's 2 kHz, so that the link goes down while frames flow.
    run_dir = tmp_path / 'link_down'
    cmd = demo_command(run_dir, '--hosts', 'split', '--link-down', '2:3',
                       params={'hosts': {'placement': {'voxelizer': 'controller'}},
                               'sim_plant': {'realtime': True}})
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)  # no hang
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    faults = json.loads((run_dir / 'faults.json').read_text())
    (drill,) = faults['drills']
    assert drill['done'] and 2.9 < drill['t_repair'] - drill['t_fault'] < 4.0
    maps = map_times(faults)
    assert maps[1] < drill['t_fault'] < maps[2]             # down in the middle of layer 2
    frames, sent = bag_frames(run_dir)
    stamps = np.array(list(frames[2].values()))
    assert (stamps < faults['wall_t0'] + drill['t_fault']).any()
    summary = json.loads((run_dir / 'summary.json').read_text())
    assert [r['layer'] for r in summary['layers']] == list(range(LAYERS))
    got, ref = tables(run_dir), tables(offline_of(run_dir))
    complete = True
    for row in summary['layers']:
        layer = row['layer']
        assert row['samples_received'] <= row['samples_expected'] == sent[layer]
        if row['samples_received'] == row['samples_expected']:
            continue
        complete = False
        # Reported incomplete: SILC learned only where the map measured.
        counts = np.load(run_dir / 'layers' / f'layer_{layer}.npz')['counts']
        unmeasured = counts == 0
        assert unmeasured.any()
        np.testing.assert_array_equal(got[layer + 1][unmeasured], got[layer][unmeasured])
    if complete:        # repaired after the link came back: the uninterrupted run's tables
        assert largest_difference(got, ref) <= 1e-4


@ROOT_ONLY
def test_a_full_disk_stops_the_loop_with_one_error_and_intact_files(tmp_path):
    disk = tmp_path / 'disk'
    disk.mkdir()
    subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=48m', 'tmpfs', str(disk)], check=True)
    try:
        run = disk / 'run'
        proc = subprocess.Popen(demo_command(run), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith('layer 1 '):
                break
        filler = disk / 'filler'
        with open(filler, 'wb') as f:     # the disk full at the start of layer 2
            try:
                while True:
                    f.write(b'\0' * (1 << 20))
                    f.flush()
            except OSError:
                pass
        t_full = time.monotonic()
        out, err = proc.communicate(timeout=300)
        stopped_after = time.monotonic() - t_full
        assert proc.returncode != 0, ''.join(lines) + out + err
        # One line says who stopped and why.
        reason = [ln for ln in err.splitlines() if ln.startswith('pbf demo: ') and ' stopped: '
                  in ln and 'No space left on device' in ln]
        assert reason, err[-3000:]
        filler.unlink()
        # The files written before are whole: every job parses, its hash is what went out.
        state = json.loads((run / 'jobs' / 'bridge_state.json').read_text())
        for xml in sorted((run / 'jobs').glob('scan_*.xml')):
            jobfile.read_job(xml, strict=True, power_range=(0.0, 400.0))
        last = run / 'jobs' / f'scan_{state["layer"]}.xml'
        assert hashlib.sha256(last.read_bytes()).hexdigest() == state['sha256']
        for path in (run / 'layers').glob('*.npz'):
            with np.load(path) as z:
                assert len(z.files) > 0
        SilcState.load(next((run / 'silc_state').glob('*.json')))
        assert not list(run.rglob('.*.tmp'))
        # No layer ran without its job file: every layer the plant finished has one.
        plant_log = (run / 'logs' / 'sim_plant.log').read_text()
        ran = {int(ln.split('layer ')[1].split(':')[0]) for ln in plant_log.splitlines()
               if ' frames, scan ' in ln}
        assert ran and all((run / 'jobs' / f'scan_{k}.xml').is_file() for k in ran)
        assert max(ran) < LAYERS - 1            # it stopped before the end
        # What bench/fault_figures.py draws.
        (tmp_path / 'disk_full.json').write_text(json.dumps({
            'exit_code': proc.returncode, 'stop_after_full_s': round(stopped_after, 2),
            'message': reason[0], 'layers_run': sorted(ran),
            'job_files': len(list((run / 'jobs').glob('scan_*.xml'))),
            'maps': len(list((run / 'layers').glob('layer_*.npz')))}))
    finally:
        subprocess.run(['umount', '-l', str(disk)], check=False)
