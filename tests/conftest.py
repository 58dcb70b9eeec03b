# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Runs that several test modules check: made once a session, when first asked for.

* :func:`split_prism`: the prism's default demo (30 layers, SILC from layer 10) split over
  two hosts (network namespaces joined by a veth link, root only: skipped elsewhere with the
  reason), through faults: 5 % of the link's packets dropped, and each node killed with
  SIGKILL in the middle of a layer of its own (:data:`SPLIT_KILLS`), restarted by the demo's
  supervisor. ``tests/test_demo_acceptance.py`` runs every prism check on it,
  ``tests/test_hosts_faults.py`` what the faults promise.
* :func:`offline_of`: the in-process loop (``pbf tune``'s, :func:`pbf_tools.tune.run_offline`)
  of a demo run's ``params.yaml``, which ``test_offline_loop_reproduces_the_prism_demo``
  checks against the one-host demo: the uninterrupted one-host run of the same seed.
"""

import fcntl
import io
import json
import os
from pathlib import Path
import subprocess
import sys

from pbf_tools import netns
import pytest

SPLIT_KILLS = {'scanner_bridge': 11, 'sim_plant': 13, 'voxelizer': 15, 'silc': 17}
"""Node -> layer of its kill in :func:`split_prism` (all controlled layers)."""

SPLIT_LOSS = 5.0
"""Share of the link's packets dropped in :func:`split_prism` [%]."""


@pytest.fixture(scope='session')
def split_prism(tmp_path_factory) -> Path:
    """Return the run directory of the prism demo across two hosts through faults.

    Made once a test run: under pytest-xdist the workers share it (the first to ask makes it
    under a lock in the run's common temporary folder, the others wait for it and read its
    outcome), so the modules that check it may run on different workers.
    """
    reason = netns.unavailable_reason()
    if reason:
        pytest.skip(f'split hosts: {reason}')
    if os.environ.get('PYTEST_XDIST_WORKER'):
        home = tmp_path_factory.getbasetemp().parent / 'split_prism'
        home.mkdir(exist_ok=True)
    else:
        home = tmp_path_factory.mktemp('split_prism')
    run_dir = home / 'run'
    outcome = home / 'outcome.json'
    with open(home / '.lock', 'w') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not outcome.is_file():
            cmd = [sys.executable, '-m', 'pbf_tools.cli', 'demo', '--hosts', 'split',
                   '--link-loss', f'{SPLIT_LOSS:g}', '--restart', 'on-crash', '--out',
                   str(run_dir)]
            for node, layer in SPLIT_KILLS.items():
                cmd += ['--kill', f'{node}@{layer}']
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
            outcome.write_text(json.dumps({'returncode': res.returncode,
                                           'output': res.stdout[-3000:] + res.stderr[-3000:]}))
            if res.returncode == 0:
                (run_dir / 'demo_stdout.txt').write_text(res.stdout)
        made = json.loads(outcome.read_text())
    assert made['returncode'] == 0, made['output']
    return run_dir


@pytest.fixture(scope='session')
def offline_of(tmp_path_factory):
    """Return ``run(run_dir) -> Path``: the in-process loop of a run's parameters, once a run."""
    from pbf_core.run_config import read_run_config
    from pbf_tools import tune
    done = {}

    def run(run_dir: Path) -> Path:
        key = Path(run_dir).resolve()
        if key not in done:
            out = tmp_path_factory.mktemp('offline') / 'run'
            tune.run_offline(read_run_config(key), out, 'offline', out=io.StringIO())
            done[key] = out
        return done[key]
    return run
