# Fixed build-plate voxel grid of a part (the same for every layer).
# Voxel (ix, iy) has index iy * nx + ix (row-major, ny rows of nx voxels).

float32 origin_x    # [mm] x of the outer corner of voxel (0, 0)
float32 origin_y    # [mm] y of the outer corner of voxel (0, 0)
float32 voxel_size  # [mm] edge length of a square voxel
uint32 nx           # number of voxels along x
uint32 ny           # number of voxels along y
