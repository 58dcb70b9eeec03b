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
