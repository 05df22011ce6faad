# The posed avatar of one frame: vertex positions only, the topology is that of the
# AvatarModel with the same avatar_id and avatar_version.

std_msgs/Header header          # stamp = capture stamp of the source frame; frame_id = world
string avatar_id
uint32 avatar_version
uint32 frame_index              # frame number in the input stream

float32[] body_vertices         # N_body x 3, metres
float32[] garment_vertices      # sum(N_garment) x 3, metres, garments in AvatarModel order
uint32[] garment_vertex_offsets # start row of each garment in garment_vertices

string[] stage_names            # stages this frame went through, in order
float32[] stage_ms              # processing time of each stage, ms
string[] effects                # effects simulated for this frame and why (later stages)
