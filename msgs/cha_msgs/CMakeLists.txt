cmake_minimum_required(VERSION 3.16)
project(cha_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/BodyParams.msg"
  "msg/KeyframeSet.msg"
  "msg/TriangleMesh.msg"
  "msg/Garment.msg"
  "msg/AvatarModel.msg"
  "msg/AvatarFrame.msg"
  "msg/AvatarStream.msg"
  DEPENDENCIES builtin_interfaces std_msgs sensor_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
