# The N frames selected for avatar reconstruction, chosen to cover the body's
# global orientation (yaw about the up axis) as evenly as possible.
# All arrays have one entry per selected frame, in increasing yaw order.

std_msgs/Header header                  # stamp = time of selection
sensor_msgs/Image[] images              # the source camera images
sensor_msgs/CameraInfo[] camera_infos   # their intrinsics (empty entries if none seen)
BodyParams[] body_params                # the body estimate of each frame
builtin_interfaces/Time[] source_stamps # capture stamps of the frames
uint32[] source_indices                 # frame number in the input stream (0-based)
float32[] yaw                           # body yaw relative to the camera, rad, (-pi, pi]
string[] reasons                        # why each frame was chosen (human readable)
float32 max_gap                         # largest yaw gap between neighbouring frames, rad
