"""QoS profiles of this package's topics (DESIGN.md section 5), named once.

``/pbf/melt_pool`` is reliable and keep-all on both sides: keep-last drops frames as soon as a
subscriber lags, whatever the depth. The per-layer topics are reliable and transient local,
so a node that starts (or restarts) late still receives the latest job, map or table.
Subscriptions to them keep a few samples, so that two layers arriving back to back (a bag
replay) are both delivered.
"""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

FRAMES = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
"""``/pbf/melt_pool``: reliable, keep all."""

LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""Publishers of ``/pbf/job``, ``/pbf/layer_done``, ``/pbf/voxel_map``, ``/pbf/power_table``."""

LATCHED_SUB = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""Subscriptions to the per-layer topics."""
