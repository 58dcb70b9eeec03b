# SPDX-License-Identifier: Apache-2.0
"""Helpers for the tests of the ``ros2`` subset (domain ids, subprocesses, comparisons)."""

import math
import os
import shutil
import subprocess
import sys
from typing import Any, Dict, List, Optional
import zlib


def domain_id_for(name: str) -> int:
    """Return a ROS_DOMAIN_ID in 20..109 derived from the pid and a test name.

    The range stays clear of :data:`pbf_tools.procs.DOMAIN_RANGE` (110..199), which runs and
    other tests lock.

    Parameters
    ----------
    name : str
        Test identifier (e.g. the pytest node id).

    Returns
    -------
    int
        A domain id that concurrent runs (different pids) and tests do not share.
    """
    return 20 + zlib.crc32(f'{os.getpid()}:{name}'.encode()) % 90


def ros2_env(domain_id: int) -> Dict[str, str]:
    """Return the environment for a ``ros2`` subprocess on ``domain_id``."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['PYTHONUNBUFFERED'] = '1'
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


def ros2_cmd(*args: str) -> List[str]:
    """Return the argv running the workspace's ``ros2`` with ``args``.

    The ``ros2`` on PATH when it is the workspace's shim (``ros2_ws/bin-ros2/ros2``),
    else the current interpreter with ``-m pbf_tools.ros2cli.main`` (what the shim runs).
    """
    found = shutil.which('ros2')
    if found and os.path.basename(os.path.dirname(found)) == 'bin-ros2':
        return [found, *args]
    return [sys.executable, '-m', 'pbf_tools.ros2cli.main', *args]


def run_ros2(*args: str, domain_id: int, timeout: float = 60.0,
             stdin: Optional[str] = None) -> subprocess.CompletedProcess:
    """Run ``ros2 ARGS`` to completion and capture its output.

    Parameters
    ----------
    *args : str
        Command-line arguments.
    domain_id : int
        ROS_DOMAIN_ID of the subprocess.
    timeout : float
        Upper bound in seconds.
    stdin : str, optional
        Text fed to stdin.

    Returns
    -------
    subprocess.CompletedProcess
        With text stdout and stderr.
    """
    return subprocess.run(
        ros2_cmd(*args), env=ros2_env(domain_id), capture_output=True, text=True,
        timeout=timeout, input=stdin)


def popen_ros2(*args: str, domain_id: int) -> subprocess.Popen:
    """Start ``ros2 ARGS`` in the background with text pipes."""
    return subprocess.Popen(
        ros2_cmd(*args), env=ros2_env(domain_id), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)


def plain(value: Any) -> Any:
    """Turn OrderedDicts into dicts (recursively) for comparisons."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain(v) for v in value]
    return value


def same(a: Any, b: Any, rel: float = 0.0) -> bool:
    """Compare nested dicts / lists / numbers, NaN equal to NaN.

    Parameters
    ----------
    a, b : Any
        Values to compare.
    rel : float
        Relative tolerance for floats.

    Returns
    -------
    bool
        True when equal.
    """
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k], rel) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y, rel) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return math.isclose(a, b, rel_tol=rel) if rel else a == b
    return a == b
