# foxglove_msgs/msg/TextAnnotation (Foxglove's ROS 2 schemas, foxglove_msgs 3.x), fields only.

builtin_interfaces/Time timestamp
foxglove_msgs/Point2 position
string text
float64 font_size
foxglove_msgs/Color text_color
foxglove_msgs/Color background_color
