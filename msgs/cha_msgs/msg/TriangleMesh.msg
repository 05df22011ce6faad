# A triangle mesh with optional per-vertex attributes. Arrays are flattened row-major.

std_msgs/Header header     # frame_id = frame of the vertices
float32[] vertices         # N x 3, metres
uint32[] faces             # M x 3, counter-clockwise seen from outside, indices < N
float32[] normals          # empty or N x 3, unit length
int32[] labels             # empty or N, semantic class per vertex (see class_names)
string[] class_names       # names of the label values 0..C-1 (empty if no labels)
uint32 skin_influences     # K: bones per vertex in skin_bones / skin_weights (0 = unskinned)
uint16[] skin_bones        # N x K bone indices into the avatar skeleton
float32[] skin_weights     # N x K weights, each row sums to 1
