# Node `stream_sender`: codes each avatar_frame (+ the body_params of its stamp) into the compact
# telepresence stream avatar_stream (cha_core.stream.codec.StreamConfig; `cha bench stream`).
/**:
  ros__parameters:
    # Quantisation of the SMPL-X rotations (rad) and the root translation (m).
    pose_step_rad: 0.0001
    transl_step_m: 0.0001
    # Garment deviation from the skinned pose: a smooth basis (coarse nodes per garment vertex,
    # nodes each vertex interpolates, coefficient step m), then what it misses at residual_step_m;
    # vertices missing less than dead_zone_m get no residual. Bound on any garment vertex:
    # max(dead_zone_m, 0.866 * residual_step_m) = 4.5 mm.
    basis_ratio: 0.1
    basis_k: 3
    coefficient_step_m: 0.002
    residual_step_m: 0.005
    dead_zone_m: 0.0045
    # A keyframe every 30 frames (1 s at 30 Hz): a late or lossy receiver resynchronises within 1 s.
    keyframe_interval: 30
    # Code each frame against the previous one; velocity extrapolation (0 = none; measured worse).
    predict: true
    velocity: 0.0
    # zstd (lzma, zlib) and its level.
    compressor: zstd
    level: 19
    # body_params kept to pair with the avatar_frame of the same stamp.
    pairing_depth: 60
