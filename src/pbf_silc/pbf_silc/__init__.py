"""Spatial iterative learning control node.

Turns the voxel feature map of a layer into the next layer's power table.
"""
