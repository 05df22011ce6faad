# Tiny graph for the launcher/recorder tests: a bag player (with --bag) feeding a recorder.
#   cha launch config/graph_test_echo.yaml --bag BAG --set recorder.output=OUT_DIR
camera_topic: /camera/image
grace_s: 1.5
nodes:
  - name: bag_player
    module: cha_ros.bag_player
    when: bag
    exit_ends_graph: true
    params:
      bag: ${bag}
      start_delay_s: 0.5
      wait_for_subscribers: [/camera/image]
  - name: recorder
    module: cha_ros.recorder
    params:
      topics: [/camera/image, /echo, /avatar]
      images: raw  # the tests compare the replayed pixels exactly
