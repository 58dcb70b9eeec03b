# Sent once the machine (or sim plant, or camera) has finished a layer.

std_msgs/Header header
uint32 layer             # layer number (0-based)
uint32 samples_sent      # frames published for this layer
string job_sha256        # SHA-256 of the job file that was run
