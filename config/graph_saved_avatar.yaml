# Streaming a saved avatar: camera (or bag) -> HPS, saved avatar file -> dynamics (posed body +
# simulated garments) -> rerun, everything recorded (no keyframes: nothing is built here). The avatar is
# built once (config/graph_demo.yaml saves every reconstructed avatar under out/avatars) and
# loaded here for every later session.
#   cha launch config/graph_saved_avatar.yaml --bag bags/demo              (replay, sim time)
#   cha launch config/graph_saved_avatar.yaml --camera-topic /my/camera    (live camera)
#   cha launch config/graph_saved_avatar.yaml --bag B --set avatar_store.load=out/avatars/X_v1.npz
# `cha demo --saved-avatar` runs the first form with the outputs under out/ and prints a latency table.
camera_topic: /camera/image_raw
grace_s: 2.0
nodes:
  - name: bag_player
    module: cha_ros.bag_player
    when: bag
    exit_ends_graph: true
    params:
      bag: ${bag}
      start_delay_s: 1.0
      # hps, rerun_bridge and recorder on the images; dynamics, rerun_bridge and recorder on
      # body_params; rerun_bridge and recorder on avatar_frame.
      wait_for_subscribers: [/camera/image_raw:3, /recorded/body_params, /body_params:3, /avatar_frame:2]
      wait_timeout_s: 20.0

  - name: avatar_store
    module: cha_ros.avatar_store
    params:
      load: bags/demo_avatar.npz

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

  # Garments by the dynamics network + global optimisation (AnimatorConfig's defaults: `cha params dynamics`).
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
      topics: [/camera/image_raw, /camera/camera_info, /recorded/body_params, /body_params, /keyframes, /avatar,
               /preview_avatar, /avatar_frame, /diagnostics]
