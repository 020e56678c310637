# sensor_msgs/msg/CompressedImage (ROS 2 common_interfaces), fields only.

std_msgs/Header header
string format
uint8[] data
