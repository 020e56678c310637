# spherefast_msgs: build with colcon in a ROS 2 workspace to use the messages from ROS 2
# (ros2 topic echo /front/image_raw/keypoints). The .msg file is the one spherefast itself
# reads, so the type hash of the built package is the one spherefast publishes with.
cmake_minimum_required(VERSION 3.8)
project(spherefast_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Keypoints.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
