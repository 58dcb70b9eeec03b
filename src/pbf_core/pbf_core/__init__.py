"""Maths of layer-to-layer spatial control for laser powder bed fusion (no rclpy).

Modules follow the reference paper (``shared/paper``); see ``DESIGN.md`` section 4 for
where each equation lives. Indices are 0-based; units are mm, s, W and K (ambient = 0).
"""

__version__ = '0.1.0'
