# Node `rerun_bridge`: logs camera images, keyframes and the posed avatar to Rerun.
/**:
  ros__parameters:
    # 'save' (write `output`), 'serve' (web viewer on 127.0.0.1:web_port, gRPC on
    # 127.0.0.1:grpc_port) or 'connect' (stream to an existing viewer at `url`).
    mode: save
    output: out/demo.rrd
    url: rerun+http://127.0.0.1:9876/proxy
    grpc_port: 9876
    web_port: 9090
    # Log camera and keyframe images (downscaled to image_max_side px on the longer side).
    log_images: true
    image_max_side: 640
    application_id: cha_ros
