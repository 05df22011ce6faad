# Telepresence, sending host: a saved avatar animated from the camera (or a bag) and sent as the
# compact stream (cha_msgs/AvatarStream on /avatar_stream, ~2 kB per frame) plus the latched
# avatar, once. The receiving host runs config/graph_stream_receiver.yaml.
#   cha launch config/graph_stream_sender.yaml --bag bags/demo
#   cha launch config/graph_stream_sender.yaml --camera-topic /my/camera --namespace /alice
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
      wait_for_subscribers: [/recorded/body_params, /body_params:2, /avatar_frame:1]
      wait_timeout_s: 20.0

  - name: avatar_store
    module: cha_ros.avatar_store
    params:
      load: bags/demo_avatar.npz

  - name: hps
    module: cha_ros.hps_node
    when: bag
    params:
      backend: replay

  - name: hps
    module: cha_ros.hps_node
    when: camera
    params:
      backend: mediapipe

  - name: dynamics
    module: cha_ros.dynamics_node
    params:
      marker_rate_hz: 0.0

  - name: stream_sender
    module: cha_ros.stream_sender
