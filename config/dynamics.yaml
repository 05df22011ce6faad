# Node `dynamics`: animates the avatar (avatar) with each frame's body parameters (body_params):
# posed body + simulated garments on avatar_frame, a decimated avatar_marker preview.
/**:
  ros__parameters:
    # Garment solver: network+global (network, then the per-frame global optimisation),
    # network, reference (implicit cloth solver, far slower than real time) or skinning.
    solver: network+global
    # Dynamics network checkpoint (`cha train dynamics`), relative to the repository.
    checkpoint: cha_core/dynamics/weights/dynamics.pt
    # Nominal frame time of the input (30 Hz) and the step of the network, s.
    frame_time_s: 0.0333333333
    # World up in the body_params frame: the camera optical frame has y down.
    up: [0.0, -1.0, 0.0]
    # Stamp gaps beyond this many frame times (dropped frames) are bridged by the skinning delta.
    catch_up_after: 1.5
    # Larger gaps, or stamps going back (a bag loop), restart the garments from the skinned pose, s.
    restart_after_s: 1.0
    # A garment straying farther than this from its skinned pose restarts from it, m.
    max_deviation_m: 0.5
    # Effects planner settings (which garments are simulated, separation pairs, budgets).
    effects_file: config/effects.yaml
    # Global optimisation (cha_core.dynamics.global_opt.GlobalOptConfig): term switches, weights,
    # Gauss-Newton iterations per frame.
    global_opt:
      spatial: true
      temporal: true
      separation: true
      collision: true
      iterations: 2
      cg_iterations: 4
    # Rate of the visualization_msgs/Marker preview on avatar_marker, Hz (0 = no marker).
    marker_rate_hz: 5.0
    # Triangle budget of the preview over body and garments.
    marker_max_triangles: 6000
    # frame_id of the outputs when the body parameters carry none.
    frame_id: world
    # Simulated garments the network steps at once, each on its own thread with torch_threads
    # intra-op threads (1: one after the other). Two garments on 2 cores: 8k vertices in 31 ms
    # instead of 53 (python -m cha_bench.dynamics.timing, docs/dynamics.md).
    garment_threads: 2
    # torch intra-op threads (1: the graph's nodes share the cores).
    torch_threads: 1
