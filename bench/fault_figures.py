# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Run the fault tests once and draw their figures from the runs they made.

``python bench/fault_figures.py [--out docs/figures]`` (root: network namespaces, a tmpfs)
runs ``tests/test_hosts_faults.py`` with its temporary folders kept (pytest ``--basetemp``)
and draws, from the run directories of those very tests: the split prism run (30 layers, 5 %
of the link's packets dropped, each node killed once and restarted), the link down for 3 s in
the middle of layer 2, and the full disk. It prints one JSON line of measured numbers per
fault and writes ``faults_<fault>.png`` (frames sent / in the bag / in the maps, frames sent
again on request, layers complete, the times of each fault, restart and map).
"""

import argparse
import json
from pathlib import Path
import subprocess
import sys
import tempfile

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def counts(run: Path) -> dict:
    """Frames sent (LayerDone), in the bag, in the maps, and sent again on request."""
    from pbf_tools import bag
    out = {'sent': {}, 'bag': {}, 'maps': {}, 'expected': {}}
    frames = {}
    for m in bag.read_messages(str(run / 'bag'), ['/pbf/melt_pool', '/pbf/layer_done',
                                                  '/pbf/voxel_map']):
        msg = bag.deserialize(m)
        if m.topic == '/pbf/melt_pool':
            frames.setdefault(msg.layer, set()).add(msg.sample)
        elif m.topic == '/pbf/layer_done':
            out['sent'][msg.layer] = msg.samples_sent
        else:
            out['maps'][msg.layer] = msg.samples_received
            out['expected'][msg.layer] = msg.samples_expected
    out['bag'] = {k: len(v) for k, v in frames.items()}
    log = run / 'logs' / 'sim_plant.log'
    again = [int(ln.split(': ')[-1].split(' frames')[0]) for ln in log.read_text().splitlines()
             if 'sent again on request' in ln]
    out['resent'] = sum(again)
    return out


def table_difference(a: Path, b: Path) -> float:
    """Return the largest difference [W] between two runs' tables."""
    from pbf_core import run_files
    ta = {k: run_files.load_power_npz(p).power for k, p in run_files.list_power_npz(a / 'layers')}
    tb = {k: run_files.load_power_npz(p).power for k, p in run_files.list_power_npz(b / 'layers')}
    return max(float(np.nanmax(np.abs(ta[k] - tb[k]))) for k in ta)


def offline(run: Path, out: Path) -> Path:
    """Run the in-process loop of ``run``'s parameters into ``out`` (the uninterrupted run)."""
    import io

    from pbf_core.run_config import read_run_config
    from pbf_tools import tune
    tune.run_offline(read_run_config(run), out, 'offline', out=io.StringIO())
    return out


def frames_figure(ax, c: dict, title: str) -> None:
    layers = sorted(c['expected'])
    x = np.arange(len(layers))
    for i, (key, label) in enumerate((('sent', 'sent (LayerDone)'), ('bag', 'in the bag'),
                                      ('maps', 'in the map'))):
        ax.bar(x + (i - 1) * 0.27, [c[key].get(k, 0) for k in layers], 0.27, label=label)
    ax.set_xticks(x, [str(k) for k in layers])
    ax.set_ylim(0, 1.4 * max([1] + list(c['sent'].values())))
    ax.set_xlabel('layer')
    ax.set_ylabel('frames')
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc='upper center', ncol=3)


def timeline(ax, faults: dict, title: str) -> None:
    """Each layer's map, the drills and the restarts on the demo's clock."""
    maps = [e for e in faults['events'] if e['event'] == 'map']
    ax.plot([e['t'] for e in maps], [e['layer'] for e in maps], 'o-', ms=3, label='map')
    for d in faults['drills']:
        if d.get('t_fault') is None:
            continue
        if d['kind'] == 'link_down':
            ax.axvspan(d['t_fault'], d['t_repair'], color='tab:red', alpha=0.25,
                       label='link down')
        else:
            ax.axvline(d['t_fault'], color='tab:red', lw=1)
            ax.text(d['t_fault'], d['layer'] - 0.9, f" kill {d['node']}", fontsize=6,
                    color='tab:red')
    for i, e in enumerate(e for e in faults['events'] if e['event'] == 'restart'):
        ax.axvline(e['t'], color='tab:green', lw=1, ls='--',
                   label='restart' if i == 0 else None)
    ax.set_xlabel('time since the demo started [s]')
    ax.set_ylabel('layer')
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc='lower right')


def save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    print(f'wrote {path} ({path.stat().st_size // 1024} kB)', file=sys.stderr)


def main() -> int:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from pbf_tools import netns
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', default=str(REPO / 'docs' / 'figures'))
    args = parser.parse_args()
    reason = netns.unavailable_reason()
    if reason:
        print(f'fault_figures: {reason}', file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix='pbf_faults_'))
    res = subprocess.run([sys.executable, '-m', 'pytest', 'tests/test_hosts_faults.py', '-q',
                          '-p', 'no:cacheprovider', '--basetemp', str(tmp / 'pytest')],
                         cwd=str(REPO))
    if res.returncode != 0:
        print('fault_figures: the fault tests failed; no figure drawn', file=sys.stderr)
        return 1
    base = tmp / 'pytest'

    # The split prism: 5 % loss, and each node killed once.
    run = next(base.glob('split_prism*')) / 'run'
    ref = offline(run, tmp / 'offline_split')
    faults = json.loads((run / 'faults.json').read_text())
    c = counts(run)
    link = faults['link']
    dropped = sum(h['dropped'] for h in link.values())
    passed = sum(h['passed'] for h in link.values())
    row = {'fault': 'loss_5', 'packets_dropped': dropped, 'packets_passed': passed,
           'frames_sent': sum(c['sent'].values()), 'frames_in_bag': sum(c['bag'].values()),
           'frames_in_maps': sum(c['maps'].values()), 'resent_on_request': c['resent'],
           'table_diff_W': table_difference(run, ref)}
    print(json.dumps(row), flush=True)
    fig, ax = plt.subplots(figsize=(8, 3))
    frames_figure(ax, c, f"5 % of the link's packets dropped ({dropped} of {dropped + passed}):"
                  ' no frame lost, tables equal')
    save(fig, out / 'faults_loss.png')
    plt.close(fig)
    maps = {e['layer']: e['t'] for e in faults['events'] if e['event'] == 'map'}
    recover = {}
    for d in faults['drills']:
        ev = next(e for e in faults['events'] if e['event'] == 'restart'
                  and e['node'] == d['node'])
        recover[d['node']] = {'layer': d['layer'], 'restart_s': round(ev['t'] - d['t_fault'], 2),
                              'map_s': round(maps[d['layer']] - d['t_fault'], 2)}
    row = {'fault': 'kill_each', 'restarts': faults['restarts'], 'recover': recover,
           'table_diff_W': table_difference(run, ref),
           'layers_complete': sum(c['maps'][k] == c['expected'][k] for k in c['expected'])}
    print(json.dumps(row), flush=True)
    fig, ax = plt.subplots(figsize=(8, 3))
    timeline(ax, faults, "kill -9 of each node (red), its restart (green), each layer's map")
    save(fig, out / 'faults_kill.png')
    plt.close(fig)

    # The link down for 3 s, the voxelizer on the controller.
    run = next(base.glob('test_link_down*')) / 'link_down'
    ref = offline(run, tmp / 'offline_link_down')
    faults = json.loads((run / 'faults.json').read_text())
    c = counts(run)
    (d,) = faults['drills']
    maps = {e['layer']: e['t'] for e in faults['events'] if e['event'] == 'map'}
    complete = sum(c['maps'][k] == c['expected'][k] for k in c['expected'])
    layers = sorted(maps)
    row = {'fault': 'link_down_3s', 'down_s': round(d['t_repair'] - d['t_fault'], 2),
           'layers_complete': complete, 'layers': len(c['expected']),
           'frames_sent': sum(c['sent'].values()), 'frames_in_maps': sum(c['maps'].values()),
           'resent_on_request': c['resent'], 'table_diff_W': table_difference(run, ref),
           'map_after_repair_s': round(maps[d['layer']] - d['t_repair'], 2),
           'layer_time_s': round((maps[layers[-1]] - maps[0]) / (len(layers) - 1), 2)}
    print(json.dumps(row), flush=True)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    frames_figure(axes[0], c, f'link down {row["down_s"]} s in layer {d["layer"]}: '
                  f'{complete} of {len(c["expected"])} layers complete')
    timeline(axes[1], faults, f'layer {d["layer"]} mapped {row["map_after_repair_s"]} s after '
             'the repair')
    save(fig, out / 'faults_link_down.png')
    plt.close(fig)

    # The full disk (one host, a 48 MB tmpfs, filled after layer 1).
    row = json.loads((next(base.glob('test_a_full_disk*')) / 'disk_full.json').read_text())
    print(json.dumps({'fault': 'disk_full', **row}), flush=True)
    fig, ax = plt.subplots(figsize=(6, 2.4))
    ax.barh(['job files', 'maps'], [row['job_files'], row['maps']],
            color=['tab:blue', 'tab:orange'])
    ax.set_xlabel('files intact after the stop')
    ax.set_title(f"disk full after layer 1: stopped {row['stop_after_full_s']:.1f} s later, exit "
                 f"{row['exit_code']}", fontsize=9)
    ax.text(0.05, -0.9, row['message'][:100], fontsize=6)
    save(fig, out / 'faults_disk_full.png')
    plt.close(fig)
    return 0


if __name__ == '__main__':
    sys.exit(main())
