# A layer's scan job, written to disk, ready for the machine (or the sim plant).

std_msgs/Header header
uint32 layer             # layer number (0-based)
string job_path          # absolute path of the SCAN XML job file
string sha256            # hex SHA-256 of the job file's bytes
uint32 num_samples       # camera samples (frames) the job yields, N_t
float32 sample_rate      # [Hz] camera sample rate the job was planned for
VoxelGrid grid           # the part's fixed voxel grid
uint8[] job_data         # the job file's bytes (its SHA-256 is sha256), so that a node on another
                         # computer needs no access to job_path; empty: read job_path
