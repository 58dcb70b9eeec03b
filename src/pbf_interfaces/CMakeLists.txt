cmake_minimum_required(VERSION 3.8)
project(pbf_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/VoxelGrid.msg"
  "msg/MeltPoolFrame.msg"
  "msg/LayerJob.msg"
  "msg/LayerDone.msg"
  "msg/VoxelMap.msg"
  "msg/PowerTable.msg"
  "msg/FrameRequest.msg"
  DEPENDENCIES std_msgs sensor_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
