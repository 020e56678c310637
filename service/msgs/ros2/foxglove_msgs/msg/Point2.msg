# foxglove_msgs/msg/Point2 (Foxglove's ROS 2 schemas, foxglove_msgs 3.x), fields only.

float64 x
float64 y
