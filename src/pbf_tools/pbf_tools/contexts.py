# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""rclpy contexts of the tools: each its own, on a chosen ROS domain, without signal handlers.

A tool's process (the demo, the recorder, a test, a benchmark) handles SIGINT and SIGTERM
itself, so its contexts install none; each is shut down with ``context.try_shutdown()``.
"""

from typing import Optional, Sequence

import rclpy
from rclpy.context import Context
from rclpy.signals import SignalHandlerOptions

__all__ = ['private_context']


def private_context(domain_id: Optional[int] = None,
                    args: Optional[Sequence[str]] = None) -> Context:
    """Return a new, initialised rclpy context.

    Parameters
    ----------
    domain_id : int, optional
        Its ROS domain (default: the environment's ``ROS_DOMAIN_ID``).
    args : sequence of str, optional
        Command-line arguments for rclpy (``--ros-args ...``).

    Returns
    -------
    rclpy.context.Context
        The context, with no signal handlers installed.
    """
    context = Context()
    domain = {} if domain_id is None else {'domain_id': domain_id}
    rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.NO,
               **domain)
    return context
