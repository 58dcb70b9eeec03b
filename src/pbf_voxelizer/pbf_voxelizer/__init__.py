"""Voxelizer node.

Turns the melt-pool frames of a layer into its voxel feature map y_s = Q y_t.
"""
