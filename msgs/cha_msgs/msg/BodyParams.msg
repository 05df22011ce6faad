# Body parameters of one frame in the SMPL-X layout.
#
# Frames: rotations are axis-angle vectors (radians, direction = axis, norm = angle).
# global_orient and transl place the body root (pelvis) in header.frame_id, which is
# the camera's optical frame (x right, y down, z forward) for an image-based
# estimate, or a world frame (y up) for mocap; body_pose rotations are relative to
# each joint's parent, in the SMPL-X rest frame (T-pose, all joint frames aligned
# with the model's axes: x left of the body, y up, z forward).
# Variable-length arrays carry the lengths stated below; nodes reject other lengths.

std_msgs/Header header        # stamp = capture time of the source image

string model                  # parameter layout, "smplx"
string gender                 # "neutral", "female" or "male"

float32[] betas               # shape coefficients, unitless (SMPL-X: 10, up to 300)
float32[] global_orient       # 3: root rotation, axis-angle, rad
float32[] body_pose           # 63: 21 body joints x axis-angle, rad, SMPL-X joint order
                              #     (left_hip, right_hip, spine1, left_knee, right_knee,
                              #     spine2, left_ankle, right_ankle, spine3, left_foot,
                              #     right_foot, neck, left_collar, right_collar, head,
                              #     left_shoulder, right_shoulder, left_elbow,
                              #     right_elbow, left_wrist, right_wrist)
float32[] jaw_pose            # 3, axis-angle, rad
float32[] leye_pose           # 3, axis-angle, rad
float32[] reye_pose           # 3, axis-angle, rad
float32[] left_hand_pose      # 45: 15 finger joints x axis-angle, rad (empty: flat hand)
float32[] right_hand_pose     # 45: 15 finger joints x axis-angle, rad (empty: flat hand)
float32[] expression          # expression coefficients, unitless (SMPL-X: 10; may be empty)
float32[] transl              # 3: root translation, metres, in header.frame_id

# Camera the parameters were estimated in.
uint8 CAMERA_NONE=0              # no camera (mocap, replay of world-frame data)
uint8 CAMERA_WEAK_PERSPECTIVE=1  # pixel = (s * (X + tx), s * (Y + ty)) in normalised
                                   # image coordinates [-1, 1] (x right, y down)
uint8 CAMERA_PINHOLE=2           # pixel = K * (R X + t) / z with K from intrinsics
uint8 camera_model
float32[] weak_perspective    # 3: [s, tx, ty], s unitless per metre, tx/ty metres
float64[] intrinsics          # 9: K row-major, pixels (CAMERA_PINHOLE only; else empty)

float32[] joint_confidence    # 22: per SMPL-X body joint (pelvis + 21 above), [0, 1]
float32 confidence            # overall estimate confidence, [0, 1]
