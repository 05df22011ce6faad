# Node `recovery`: the segmenter's avatar (segmented_avatar, latched) -> rest-state garments,
# edge-collapsed to a uniform density: the animatable avatar (avatar, cha_msgs/AvatarModel, latched).
/**:
  ros__parameters:
    # Garments with more vertices are remeshed by C = L x K edge collapse to this many (0 = keep).
    # The dynamics stage's cost grows with it (about 20 ms per frame per 2k garment vertices).
    target_vertex_count: 3000
    # Collapse before the recovery (several times faster on 10k-vertex reconstructions) rather
    # than after it (the paper's order).
    remesh_first: true
    # Static recovery (Eq. 9-13): multipliers on the material's bending stiffness and Lamé
    # parameters (membrane keeps the reconstructed size), Eq. 13's weight (J), Newton budget and
    # the residual acceleration that counts as static (m/s^2). 30 iterations: in `cha bench cloth
    # --part recovery` 20 iterations already remove as much wrinkle excess as 60 (91.6 / 91.5 %)
    # in a third of the time; the reconstructed pants of bags/demo stopped at the 60 cap anyway.
    bending_scale: 1.0
    membrane_scale: 1.0
    smoothness_weight: 1.0e-6
    max_iterations: 30
    tolerance: 0.05
    # frame_id of the published AvatarModel.
    frame_id: canonical
    # torch intra-op threads (0 = torch's default, one per core); 1 because the graph's nodes share the cores.
    torch_threads: 1
