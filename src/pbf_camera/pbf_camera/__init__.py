"""Coaxial melt-pool camera node.

Basler pylon, OpenCV device or video, or an image folder, published as MeltPoolFrame.
"""
