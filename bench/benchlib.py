# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""What the benchmarks share: their JSON line, the best of repeated timings, a ROS peer node.

A benchmark prints one JSON line per measurement, ``{"name", "value", "unit", "baseline",
"ratio"}`` (:func:`emit`), which ``bench/run.py`` collects into ``bench/README.md``.
"""

import json
import math
import time
from typing import Callable, Optional, Tuple


def emit(name: str, value: Optional[float], unit: str, baseline: Optional[float],
         ratio: Optional[float], digits: int = 6) -> None:
    """Print one measurement as a JSON line (``digits`` significant); None: not measured."""
    def rounded(x: Optional[float]) -> Optional[float]:
        return None if x is None else float(f'{float(x):.{digits}g}')

    print(json.dumps({'name': name, 'value': rounded(value), 'unit': unit,
                      'baseline': rounded(baseline), 'ratio': rounded(ratio)}), flush=True)


def best_of(func: Callable[[], object], repeats: int = 5) -> float:
    """Return the smallest wall time [s] of ``repeats`` calls of ``func``."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        func()
        best = min(best, time.perf_counter() - t0)
    return best


def ros_peer(domain_id: int, name: str) -> Tuple[object, object, object]:
    """Return ``(context, node, executor)``: a node of its own context on ``domain_id``.

    Close with ``executor.shutdown()``, ``node.destroy_node()``, ``context.try_shutdown()``.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from pbf_tools.contexts import private_context
    context = private_context(domain_id)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    return context, node, executor


def cpu_seconds(pid: int) -> float:
    """Return the user + system CPU seconds of process ``pid`` (from /proc)."""
    import os
    from pathlib import Path
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


class RosPeer:
    """A ROS domain of its own, a process group on it, and this process's node there.

    Attributes
    ----------
    tmp : Path
        A new temporary folder (``logs/`` holds the processes' output).
    discovery : str
        ``ROS_AUTOMATIC_DISCOVERY_RANGE`` of the node and the processes (``SUBNET`` across
        network namespaces).
    group : pbf_tools.procs.ProcessGroup
        Processes started on the domain (stopped by :meth:`close`).
    node, executor : rclpy objects
        This process's node (:func:`ros_peer`), spun by :meth:`spin_until`.
    """

    def __init__(self, prefix: str, name: str, discovery: str = 'LOCALHOST') -> None:
        import os
        from pathlib import Path
        import tempfile

        from pbf_tools.procs import allocate_domain, ProcessGroup
        self.domain = allocate_domain()
        self.tmp = Path(tempfile.mkdtemp(prefix=prefix))
        env = dict(os.environ, ROS_DOMAIN_ID=str(self.domain.domain_id),
                   ROS_AUTOMATIC_DISCOVERY_RANGE=discovery)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = discovery
        self.group = ProcessGroup(self.tmp / 'logs', env)
        self.context, self.node, self.executor = ros_peer(self.domain.domain_id, name)

    def spin_until(self, cond: Callable[[], bool], timeout: float, what: str,
                   period: float = 0.01) -> None:
        """Spin until ``cond()``; exit the benchmark with ``what`` after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while not cond():
            self.executor.spin_once(timeout_sec=period)
            if time.monotonic() > deadline:
                raise SystemExit(f'{what} (within {timeout:.0f} s)')

    def close(self) -> None:
        """Stop the processes, destroy the node, give the domain back."""
        self.group.stop_all()
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()
        self.domain.release()


def constant_job(part, grid, layer: int, scan, folder):
    """Plan ``layer`` at a constant 250 W, write its job into ``folder``: ``(plan, LayerJob)``."""
    from pathlib import Path

    import numpy as np
    from pbf_core import jobfile
    from pbf_core.scanpath import plan_layer
    from pbf_interfaces.msg import LayerJob
    from pbf_tools.conversions import grid_to_msg
    plan = plan_layer(part, layer, scan, grid)
    path = Path(folder) / f'scan_{part.name}_{layer}.xml'
    sha = jobfile.write_job(plan, np.full(grid.num_voxels, 250.0), path)
    return plan, LayerJob(layer=layer, job_path=str(path), sha256=sha,
                          num_samples=plan.num_samples, sample_rate=2000.0,
                          grid=grid_to_msg(grid))
