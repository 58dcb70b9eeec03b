# Per-voxel laser power look-up table u_s for one layer.

std_msgs/Header header
uint32 layer             # the layer this table is for (0-based)
VoxelGrid grid           # the part's fixed voxel grid
float32[] power          # [W] row-major ny * nx powers, NaN = nominal power
float32 nominal_power    # [W]
float32 min_power        # [W] lowest power the laser may be commanded to
float32 max_power        # [W] highest power the laser may be commanded to
