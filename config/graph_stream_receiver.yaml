# Telepresence, receiving host: the compact stream (/avatar_stream) and the latched avatar (/avatar,
# sent once) from the sending host (config/graph_stream_sender.yaml) are rebuilt into full
# /avatar_frame and /avatar_marker (RViz / Foxglove) and shown by rerun. The receiver reports
# synced / waiting for keyframe / avatar version mismatch on /diagnostics.
#   cha launch config/graph_stream_receiver.yaml                       (on the receiving host)
#   cha launch config/graph_stream_receiver.yaml --namespace /remote    (beside the sender on one host:
#       the rebuilt /remote/avatar_frame must not feed the sender's stream_sender, which reads /avatar_frame)
#   cha launch config/graph_stream_receiver.yaml --set rerun_bridge.mode=serve
# The stream and the avatar are absolute names, so they are the sender's under any --namespace.
grace_s: 2.0
nodes:
  - name: stream_receiver
    module: cha_ros.stream_receiver
    remaps: {avatar_stream: /avatar_stream, avatar: /avatar}
    params:
      marker_rate_hz: 5.0

  - name: rerun_bridge
    module: cha_ros.rerun_bridge
    remaps: {avatar: /avatar}
    params:
      output: out/telepresence.rrd
      log_images: false
