# foxglove_msgs/msg/ImageAnnotations (Foxglove's ROS 2 schemas, foxglove_msgs 3.x, MIT
# licence), fields only.

foxglove_msgs/CircleAnnotation[] circles
foxglove_msgs/PointsAnnotation[] points
foxglove_msgs/TextAnnotation[] texts
