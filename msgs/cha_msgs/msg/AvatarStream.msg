# One frame of an avatar in the compact telepresence stream (cha_core.stream.codec): the body
# pose and the garments' deviation from their skinned pose, quantised and compressed. The
# receiver rebuilds the full AvatarFrame from it and the latched AvatarModel with the same
# avatar_id and avatar_version (rest garments, skeleton, skin weights are never re-sent).
# Predicted frames need the previous frame; a keyframe needs none (every few seconds), so a
# receiver that joins late or loses a frame resynchronises at the next keyframe.

std_msgs/Header header          # stamp = capture stamp of the source frame; frame_id = the frame
                                # of the rebuilt vertices (that of the source AvatarFrame)
string avatar_id                # the AvatarModel this frame animates
uint32 avatar_version           # its version; receivers drop frames of another version
uint32 sequence                 # frame number in this stream, +1 per frame (wraps at 2^32);
                                # repeated inside the payload, which is authoritative
bool keyframe                   # true: decodable on its own; false: predicted from frame sequence - 1
string codec                    # payload format, "cha-deviation-v1"
uint8[] payload                 # the coded frame (header with quantisation steps in m / rad,
                                # CRC-32, compressed body); see cha_core/stream/codec.py
