# Node `segmenter`: the canonical mesh (canonical_mesh, latched) + the keyframe set it was built
# from (keyframes, latched; paired by header stamp) -> inner body + raw garments
# (segmented_avatar, cha_msgs/AvatarModel, latched) and the labelled mesh (labelled_mesh, latched).
/**:
  ros__parameters:
    # Clothing segmentation checkpoint; empty = the shipped cha_core/cloth/weights/segmentation.pt.
    segmentation_weights: ""
    # Avatar .npz whose anny body and skeleton the person was reconstructed around (its
    # garments are ignored); empty = the mean anny body. Use the reconstructor's body_avatar.
    body_avatar: ""
    # Each separated avatar is <avatar_id_prefix>-<n>, version 1.
    avatar_id_prefix: reconstructed
    # Eq. 8 view weight |cos θ|^p and the grazing-angle cut.
    angle_power: 1.0
    min_cosine: 0.05
    # Cleanup: rounds of 1-ring majority vote, smallest same-label island kept (vertices).
    smoothing_iterations: 2
    min_region_vertices: 40
    # A dress and a top + bottom exclude each other: the outfit fewer vertices vote for loses
    # its classes (the network calls the band where top and bottom meet "dress").
    exclusive_outfit: true
    # Inner body: octree depth of the screened Poisson surface (8 ~ 7 mm voxels).
    poisson_depth: 8
    # Garment pieces with fewer faces are dropped.
    min_component_faces: 20
    # Recent keyframe sets kept for pairing with a canonical mesh that arrives later.
    keyframe_sets_kept: 4
    # torch intra-op threads (0 = torch's default, one per core); 1 because the graph's nodes share the cores.
    torch_threads: 1
    # Vertical field of view (degrees) assumed for keyframes that come with neither a camera info K
    # nor pinhole body parameters (a camera without CameraInfo; the same value as hps assumes).
    assumed_vertical_fov_deg: 50.0
