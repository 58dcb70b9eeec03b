# Asks the frame source (sim plant, camera) to send frames of a layer again: a voxelizer that
# lost them (restarted in the middle of the layer, or a link that stayed down longer than the
# transport's repair) requests what its layer still lacks.

std_msgs/Header header
uint32 layer             # layer number (0-based)
string job_sha256        # SHA-256 of the layer's job (a source answers only for the job it ran)
uint32[] samples         # the frames wanted again (0-based samples); empty: every frame
