# Node `frame_selector`: chooses the frames that best cover the body's yaw and
# publishes them on keyframes (cha_msgs/KeyframeSet, latched).
/**:
  ros__parameters:
    # Number of keyframes N; the CHA paper reconstructs from 5 views.
    num_keyframes: 5
    # Frames whose body estimate confidence is below this are ignored.
    min_confidence: 0.5
    # Frames closer in yaw than this (deg) keep only the better one (higher confidence,
    # then earlier); also bounds the frames held in memory to 360 / this value.
    dedupe_tolerance_deg: 4.0
    # The set is ready when its largest yaw gap <= 360/N + this (deg) ...
    coverage_tolerance_deg: 10.0
    # ... or after this many paired frames (30 s at 30 fps), with whatever coverage exists.
    max_frames: 900
    # Frame of BodyParams.global_orient: 'camera' (optical frame, y down; image-based
    # estimates) or 'world' (y up; mocap).
    yaw_frame: camera
    # After the first set, publish again whenever the largest gap shrinks by improvement_deg.
    republish_on_improvement: true
    improvement_deg: 2.0
    # Image and body parameters pair when their stamps differ by at most this (ms).
    stamp_tolerance_ms: 1.0
    # Unpaired images / parameters / camera infos kept while waiting for their partner.
    pair_buffer: 10
    # QoS of camera/image_raw and camera/camera_info: 'reliable' or 'best_effort'.
    camera_qos: reliable
