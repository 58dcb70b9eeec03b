# Voxel feature map y_s(l) = Q y_t of one layer.

std_msgs/Header header
uint32 layer             # layer number (0-based)
string feature           # feature name, e.g. 'area'
string unit              # feature unit, e.g. 'px'
VoxelGrid grid           # the part's fixed voxel grid
float32[] values         # [unit] row-major ny * nx values, NaN = no sample in the voxel
uint32[] counts          # samples averaged into each voxel, row-major ny * nx
uint32 samples_received  # valid frames averaged into the map
uint32 samples_expected  # frames the layer's job yields, N_t
