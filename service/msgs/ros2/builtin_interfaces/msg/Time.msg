# builtin_interfaces/msg/Time (ROS 2 rcl_interfaces), fields only.

int32 sec
uint32 nanosec
