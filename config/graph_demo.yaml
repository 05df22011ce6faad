# The whole CHA-ROS pipeline: camera (or bag) -> HPS -> frame selector -> reconstructor
# (canonical clothed mesh) -> segmenter (inner body + garments) -> recovery (rest-state
# garments: the animatable avatar on /avatar, saved under out/avatars by the avatar store)
# -> dynamics (posed body + simulated garments) -> rerun, everything recorded.
#   cha launch config/graph_demo.yaml --bag bags/demo              (replay, sim time)
#   cha launch config/graph_demo.yaml --camera-topic /my/camera    (live camera)
# On a bag, pass 1 selects the keyframes and the avatar is built from them (about a minute on
# 2 CPU cores); the player waits for /avatar, then pass 2 animates it. `cha demo` runs the
# first form with the outputs under out/ and prints a latency table.
camera_topic: /camera/image_raw
grace_s: 3.0
nodes:
  - name: bag_player
    module: cha_ros.bag_player
    when: bag
    exit_ends_graph: true
    params:
      bag: ${bag}
      start_delay_s: 1.0
      passes: 2
      replay_after_topic: /avatar
      replay_wait_timeout_s: 600.0
      # the dynamics node prepares a new avatar in about 4 s on 2 loaded cores
      replay_delay_s: 8.0
      # hps, frame_selector, rerun_bridge and recorder on the images; frame_selector,
      # dynamics and recorder on body_params; reconstructor, segmenter and recorder on the
      # keyframes; rerun_bridge and recorder on avatar_frame.
      wait_for_subscribers: [/camera/image_raw:4, /recorded/body_params, /body_params:3, /keyframes:3,
                             /avatar_frame:2]
      wait_timeout_s: 30.0

  # Replay of the bag's recorded parameters; MediaPipe on a live camera or a camera-only bag.
  - name: hps
    module: cha_ros.hps_node
    when: recorded_body
    params:
      backend: replay

  - name: hps
    module: cha_ros.hps_node
    when: estimated_body
    params:
      backend: mediapipe

  - name: frame_selector
    module: cha_ros.selection_node

  # The avatar build (reconstructor, segmenter, recovery) runs at nice 10, so that it cannot
  # starve the per-frame stream (hps, dynamics, viewer). body_avatar: the person's body model
  # fit (its shape; the file's garments are not used).
  - name: reconstructor
    module: cha_ros.recon_node
    nice: 10
    params:
      body_avatar: bags/demo_avatar.npz

  - name: segmenter
    module: cha_ros.separation_node
    nice: 10
    params:
      body_avatar: bags/demo_avatar.npz

  - name: recovery
    module: cha_ros.recovery_node
    nice: 10

  # Saves every new avatar (and applies /avatar_edit commands to it).
  - name: avatar_store
    module: cha_ros.avatar_store
    params:
      save_dir: out/avatars

  - name: dynamics
    module: cha_ros.dynamics_node

  # The viewer is not on the per-frame path: below the stream's nodes when the cores are short.
  - name: rerun_bridge
    module: cha_ros.rerun_bridge
    nice: 5
    params:
      output: out/demo.rrd

  - name: recorder
    module: cha_ros.recorder
    params:
      output: out/session
      log_clock: system
      topics: [/camera/image_raw, /camera/camera_info, /recorded/body_params, /body_params, /keyframes,
               /canonical_mesh, /labelled_mesh, /segmented_avatar, /avatar, /preview_avatar,
               /avatar_frame, /diagnostics]
