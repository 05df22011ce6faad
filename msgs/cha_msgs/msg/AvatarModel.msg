# An animatable avatar in its canonical pose: the inner body, its skeleton and the
# separate garments. Published reliable + transient_local, so late nodes get it.
# A new avatar (or an edit) increments version; consumers reset their state on change.

std_msgs/Header header        # frame_id = canonical frame (y up, metres)
string avatar_id
uint32 version

string body_model             # body model the skeleton and shape come from, e.g. "anny"
string[] shape_names          # names of the body model's shape parameters
float32[] shape_values        # their values
string canonical_pose         # name of the canonical pose, e.g. "t-pose"

string[] bone_names           # B skeleton bones
int32[] bone_parents          # B parent indices (-1 = root), parents before children
float32[] bone_rest_transforms  # B x 16, row-major 4x4 bone-to-canonical transforms

TriangleMesh body             # inner body mesh, skinned to the skeleton
Garment[] garments
