# foxglove_msgs/msg/Color (Foxglove's ROS 2 schemas, foxglove_msgs 3.x), fields only:
# red, green, blue, alpha in 0..1.

float64 r
float64 g
float64 b
float64 a
