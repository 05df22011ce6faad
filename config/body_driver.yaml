# Node `body_driver`: poses the avatar (avatar) with each frame's body parameters
# (body_params) and publishes avatar_frame plus a decimated avatar_marker preview.
/**:
  ros__parameters:
    # Rate of the visualization_msgs/Marker preview on avatar_marker, Hz (0 = no marker).
    marker_rate_hz: 5.0
    # Triangle budget of the preview over body and garments (a fixed, evenly spread face subset).
    marker_max_triangles: 6000
    # frame_id of the outputs when the body parameters carry none.
    frame_id: world
    # torch intra-op threads for the per-frame posing (1 is fastest for these tiny tensors).
    torch_threads: 1
