# Node `hps`: body parameters (cha_msgs/BodyParams on body_params) for every camera image.
/**:
  ros__parameters:
    # Body estimator. 'replay' republishes recorded parameters (recorded/body_params)
    # re-stamped with the matching camera image; 'mediapipe' estimates them from the image.
    backend: replay
    # QoS of camera/image_raw: 'reliable' (keep newest, as the project's own nodes and bag
    # replay publish) or 'best_effort' (camera drivers' sensor-data QoS).
    camera_qos: reliable
    # An image matches recorded parameters whose stamp is within this many ms.
    stamp_tolerance_ms: 1.0
    # How long an image waits for its recorded parameters before it is dropped (s), and
    # how many images may wait at once (the oldest is dropped when full).
    pending_wait_s: 0.5
    pending_images: 4
    # Recorded parameter sets kept for lookup (oldest stamps evicted): 20 s at 30 fps.
    replay_capacity: 600
    # Backend 'mediapipe' (image-based; install with scripts/install_mediapipe.sh):
    # pose model lite/full/heavy, per-frame detection instead of tracking, detection threshold,
    # a full body fit every keyframe_interval frames (warm-started fits in between, redone in
    # full when their landmark residual exceeds refit_rms_mm), and the vertical field of view
    # assumed when no camera/camera_info is published.
    mediapipe_model: full
    static_image_mode: false
    min_detection_confidence: 0.5
    keyframe_interval: 30
    refit_rms_mm: 60.0
    assumed_vertical_fov_deg: 50.0
    # MediaPipe's person segmentation, and a per-frame pose refinement against that mask
    # (keypoints + silhouette, cha_core.hps.refine; ~0.1-0.7 s per frame on 2 loaded cores).
    segmentation: false
    refine_silhouette: false
