# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Voxelizer capacity and layer-end latency across a network link, against one host.

``bench_voxelizer_node.measure`` in one command, each run a process of its own (Fast DDS
reads its profiles once a process), in :data:`ROUNDS` interleaved rounds of: one host, with
the Fast DDS profile ``pbf demo`` gives one host (``pbf_tools.demo.FASTDDS_PROFILES``:
shared memory and UDP, 100 ms heartbeats), then the voxelizer and SILC on another host, over
a veth link between two network namespaces with the profile of ``pbf demo --hosts split``
(UDPv4 only, datagrams of one Ethernet frame). The best of the rounds of each is reported,
with the one-host figure of the same command as its baseline:

* ``veth_voxelizer_node_fps``: frames/s of burst layers, zero loss; ``ratio`` = over the
  link / one host (higher is better);
* ``veth_voxelizer_layer_end_ms``: LayerDone -> VoxelMap on the largest half-ellipsoid layer
  at 2 kHz; ``ratio`` = over the link / one host (lower is better);
* ``veth_layer_end_to_power_table_ms``: LayerDone -> PowerTable, the same way.

Root only (network namespaces); elsewhere it prints one line saying why and exits 0.
"""

import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile

from benchlib import emit

HERE = Path(__file__).resolve().parent

ROUNDS = 2
"""Interleaved rounds of each placement."""


def main() -> int:
    from pbf_tools import netns
    from pbf_tools.demo import FASTDDS_PROFILES, FASTDDS_PROFILES_ENV
    reason = netns.unavailable_reason()
    if reason:
        print(f'bench_hosts: skipped: {reason}', file=sys.stderr)
        return 0
    profile = Path(tempfile.mkdtemp(prefix='bench_hosts_')) / 'fastdds_profiles.xml'
    profile.write_text(FASTDDS_PROFILES)

    def measure(*flags: str) -> dict:
        env = dict(os.environ, **{FASTDDS_PROFILES_ENV: str(profile)})
        res = subprocess.run([sys.executable, str(HERE / 'bench_voxelizer_node.py'), '--raw',
                              *flags], capture_output=True, text=True, timeout=1200, env=env)
        if res.returncode != 0:
            raise SystemExit(f'bench_voxelizer_node {" ".join(flags)}: {res.stderr[-500:]}')
        return json.loads(res.stdout.strip().splitlines()[-1])
    runs = {'one': [], 'split': []}
    for _ in range(ROUNDS):
        runs['one'].append(measure())
        runs['split'].append(measure('--split'))
    best = {}
    for where, rows in runs.items():
        best[where] = {'fps': max(r['fps'] for r in rows),
                       'layer_end_ms': min(r['layer_end_ms'] for r in rows),
                       'to_table_ms': min(r['to_table_ms'] for r in rows)}
    one, two = best['one'], best['split']
    emit('veth_voxelizer_node_fps', round(two['fps']), 'frames/s', round(one['fps']),
         round(two['fps'] / one['fps'], 3))
    emit('veth_voxelizer_layer_end_ms', round(two['layer_end_ms'], 1), 'ms',
         round(one['layer_end_ms'], 1), round(two['layer_end_ms'] / one['layer_end_ms'], 3))
    emit('veth_layer_end_to_power_table_ms', round(two['to_table_ms'], 1), 'ms',
         round(one['to_table_ms'], 1), round(two['to_table_ms'] / one['to_table_ms'], 3))
    return 0


if __name__ == '__main__':
    sys.exit(main())
