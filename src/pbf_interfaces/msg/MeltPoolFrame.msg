# One coaxial melt-pool camera frame, taken at one camera sample of a layer.

std_msgs/Header header   # stamp: capture time; frame_id: camera frame
uint32 layer             # layer number (0-based) the frame belongs to
uint32 sample            # 0-based frame index within the layer (frame k is y_t(k+1))
sensor_msgs/Image image  # mono8 image, 64 x 64 at 20 um/px by default
float32 x                # [mm] laser position on the build plate, NaN if unknown
float32 y                # [mm] laser position on the build plate, NaN if unknown
float32 power            # [W] commanded laser power at this sample, NaN if unknown
