cmake_minimum_required(VERSION 3.8)
project(lfl_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TrajectoryChunk.msg"
  "msg/LearnerProgress.msg"
  "msg/RewardModel.msg"
  "msg/ObserverProgress.msg"
  "srv/TriggerInference.srv"
  "srv/ObserverStatus.srv"
  "srv/ObserverPolicyStatus.srv"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
