# Node `reconstructor`: the keyframe set (keyframes, cha_msgs/KeyframeSet, latched) -> the
# canonical clothed avatar mesh with skin weights (canonical_mesh, cha_msgs/TriangleMesh, latched).
# Seconds per step are logged and reported on /diagnostics (seconds_<step>).
/**:
  ros__parameters:
    # Frame fusion of the implicit network (paper Eq. 3): 'attention' or 'average' (the ablation);
    # selects the shipped implicit.pt or implicit_average.pt unless implicit_weights is set.
    fusion: attention
    # Network weights or training checkpoints; empty = the shipped files in cha_core/recon/weights/.
    normal_weights: ""
    implicit_weights: ""
    # Finest marching-cubes grid (cells per axis, = coarse_resolution * 2^k). 128 keeps hands
    # and fingertips; 64 is ~4x faster and loses about 6 cm of the fingers.
    resolution: 128
    coarse_resolution: 32
    # Keyframes used, spread evenly over the set (0 = all of them).
    max_frames: 0
    # Working resolution of the networks (px); the shipped weights were trained at 128.
    image_size: 128
    # Metres around the body's box searched for clothing (loose garments reach past it).
    padding: 0.15
    # Seconds a keyframe set must stand unreplaced before its reconstruction starts (the
    # frame selector improves a set in quick bursts: the demo bag's two sets come 0.1 s apart).
    settle_s: 1.0
    # Avatar .npz whose anny body the clothing is reconstructed around (the HPS subject's
    # shape); empty = the mean anny body.
    body_avatar: ""
    # torch intra-op threads (0 = torch's default, one per core); 1 because the graph's nodes share the cores.
    torch_threads: 1
    # Vertical field of view (degrees) assumed for keyframes that come with neither a camera info K
    # nor pinhole body parameters (a camera without CameraInfo; the same value as hps assumes).
    assumed_vertical_fov_deg: 50.0
